"""ONNX export: parity with the PyTorch path in onnxruntime, dynamic batch, refusals, CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from mapkit import __version__
from mapkit.cli import main
from mapkit.errors import OutputExistsError
from mapkit.scans.dataset import open_dataset
from mapkit.train.checkpoint import CheckpointError, load_model
from mapkit.train.export import export_onnx
from mapkit.train.loop import TrainConfig, train
from mapkit.train.preprocess import preprocess_ranges
from tests.test_train import TINY, _dataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(dataset, checkpoint, onnx) from a 1-epoch tiny run."""
    root = tmp_path_factory.mktemp("export")
    ds = _dataset(root, 400)
    res = train(ds, root / "m.pt", TrainConfig(**{**TINY.__dict__, "epochs": 1}), progress=False)
    return ds, res.best_path, export_onnx(res.best_path, root / "m.onnx")


def _torch_pose(ckpt: Path, ranges: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    net, spec, norm, _ = load_model(ckpt)
    x = torch.from_numpy(preprocess_ranges(ranges, spec, yaw_rad=yaw))
    with torch.no_grad():
        return norm.denormalize(net(x).numpy())


def test_onnx_matches_pytorch(exported: tuple[Path, Path, Path]) -> None:
    ds_path, ckpt, onnx_path = exported
    ds = open_dataset(ds_path)
    rows = np.arange(40)
    ranges = np.array(ds.ranges_m[rows], dtype=np.float32)
    yaw = np.asarray(ds.poses[rows, 2], dtype=np.float32)
    assert np.isposinf(ranges).any(), "the test scans should contain +inf no-returns"
    rng = np.random.default_rng(0)
    ranges[rng.random(ranges.shape) < 0.05] = np.nan
    ranges[3, :10] = 0.0  # also no returns
    assert np.isnan(ranges).any()
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["ranges", "yaw_rad"]
    assert [o.name for o in sess.get_outputs()] == ["pose"]
    want = _torch_pose(ckpt, ranges, yaw)
    got = sess.run(["pose"], {"ranges": ranges, "yaw_rad": yaw})[0]
    assert got.shape == (40, 2) and got.dtype == np.float32
    err = float(np.abs(got - want).max())
    print(f"onnx vs pytorch: max |diff| {err:.2e} m over {len(rows)} scans")
    assert err <= 1e-4
    for n in (1, 7):  # dynamic batch
        out = sess.run(["pose"], {"ranges": ranges[:n], "yaw_rad": yaw[:n]})[0]
        assert out.shape == (n, 2)
        assert float(np.abs(out - want[:n]).max()) <= 1e-4


def test_metadata(exported: tuple[Path, Path, Path]) -> None:
    _, ckpt, onnx_path = exported
    _, spec, _, _ = load_model(ckpt)
    props = {p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}
    assert props["mapkit_version"] == __version__
    assert props["beams"] == str(spec.beams) and float(props["range_max_m"]) == spec.range_max_m
    assert props["heading"] == "known"


def test_refuses_existing_output_and_bad_input(exported: tuple[Path, Path, Path], tmp_path: Path) -> None:
    _, ckpt, onnx_path = exported
    before = onnx_path.read_bytes()
    with pytest.raises(OutputExistsError, match="already exists"):
        export_onnx(ckpt, onnx_path)
    assert onnx_path.read_bytes() == before
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a mapkit checkpoint"):
        export_onnx(junk, tmp_path / "j.onnx")
    assert not (tmp_path / "j.onnx").exists()


def test_cli_export(
    exported: tuple[Path, Path, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _, ckpt, _ = exported
    monkeypatch.chdir(tmp_path)
    assert main(["export", "-o", "m.onnx"]) == 2
    assert "no model given" in capsys.readouterr().err
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert main(["export", str(junk), "-o", "m.onnx"]) == 2
    err = capsys.readouterr().err
    assert "not a mapkit checkpoint" in err and err.count("\n") == 1
    assert main(["export", str(ckpt), "-o", "m.onnx"]) == 0
    out = capsys.readouterr().out
    assert str(ckpt) in out and "m.onnx" in out and (tmp_path / "m.onnx").is_file()
    assert main(["export", str(ckpt), "-o", "m.onnx"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["export", str(ckpt), "-o", "m.onnx", "--force"]) == 0
    assert main(["export", str(ckpt), "-o", "deploy/v1/m.onnx"]) == 0  # missing parents are made
    assert (tmp_path / "deploy" / "v1" / "m.onnx").is_file()
    (tmp_path / "mapkit.yaml").write_text(f"model: {ckpt}\n")
    assert main(["export", "-o", "w.onnx"]) == 0
    assert (tmp_path / "w.onnx").is_file()
    with pytest.raises(SystemExit) as info:
        main(["export", "--help"])
    assert info.value.code == 0
    assert "examples:" in capsys.readouterr().out
