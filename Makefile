# mapkit: `make demo` and `make test` are all the set-up a fresh clone needs.
VENV  ?= .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.mapkit-installed

.PHONY: install demo test lint typecheck pytest bench clean

$(STAMP): pyproject.toml tools/install.sh
	bash tools/install.sh
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	bash tools/demo.sh

lint: $(STAMP)
	$(VENV)/bin/ruff check .

typecheck: $(STAMP)
	bash tools/typecheck.sh

pytest: $(STAMP)
	$(PY) -m pytest

test: lint typecheck pytest

bench: $(STAMP)
	$(PY) benchmarks/run.py

clean:
	rm -rf .build demo_out .pytest_cache .mypy_cache .ruff_cache
