#!/usr/bin/env bash
# `make demo`: the pipeline on bundled data, in demo_out/. Works on a fresh clone; also cleans
# the real Intel map when ../shared/data is present.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
VENV=${VENV:-.venv}
mapkit="$root/$VENV/bin/mapkit"
py="$root/$VENV/bin/python"
out=demo_out
mkdir -p "$out"
cd "$out"
rm -f mapkit.yaml

echo "== 1. generate the bundled 12 x 16 m apartment (the paper's section 4)"
"$mapkit" generate --rooms 5 --seed 0 --size 12x16 -o apartment.yaml --force
"$mapkit" info apartment.yaml

echo
echo "== 2. make it look like a GMapping map (tilted 6 deg, speckle, ray fans through windows)"
"$py" - <<'PY'
from mapkit.occupancy.degrade import slam_like
from mapkit.occupancy.occmap import load_map, save_map
m = slam_like(load_map("apartment.yaml"), tilt_deg=6.0, window_fans=3, seed=1)
print("wrote", *save_map(m, "apartment_slam.yaml", force=True))
PY

echo
echo "== 3. clean it (mapkit clean): the tilt it must find is 6 deg"
"$mapkit" clean apartment_slam.yaml -o apartment_slam_clean.yaml --force

echo
echo "== 4. synthesize the paper's dataset on the bundled apartment (50,000 scans, 360 beams, heading known)"
"$mapkit" synth --map apartment.yaml --n 50000 --seed 0 -o apartment_ds --force

echo
echo "== 5. train a short CPU run on it (fast preset, ${DEMO_TRAIN_MIN:=3} min budget) and export it to ONNX"
"$mapkit" train apartment_ds -o apartment_model.pt --time-budget-min "$DEMO_TRAIN_MIN" --force --quiet
"$mapkit" export apartment_model.pt -o apartment_model.onnx --force

echo
echo "== 6. simulate a robot run through the apartment (60 s at 10 Hz) and record it as MCAP"
"$mapkit" simulate --map apartment.yaml --duration 60 -o apartment_run.mcap --force --quiet

echo
echo "== 7. evaluate the model on the recording against its ground truth"
"$root/$VENV/bin/evaluate" apartment_run.mcap --model apartment_model.pt --map apartment.yaml -o apartment_report --force --quiet

echo
echo "== 8. localize the same drive with nothing but the map (mapkit localize: global search, no heading, no training)"
"$mapkit" localize apartment_run.mcap --map apartment.yaml -o apartment_localized --force --quiet
"$root/$VENV/bin/evaluate" apartment_run.mcap --map apartment.yaml --method correlative -o apartment_report_correlative --force --quiet

echo
echo "== 8b. the same drive tracked from a cold start half-way (--track: hypotheses carried across scans,"
echo "       motion from scan matching): scans to the first fix, beside the single scan's first confident one"
"$mapkit" localize apartment_run.mcap --map apartment.yaml --track --from 0.5 -o apartment_tracked --force --quiet
"$root/$VENV/bin/python" - apartment_tracked <<'PY'
import csv, json, sys
out = sys.argv[1]
first = json.load(open(f"{out}/summary.json"))["track"]["first_fix"]
rows = list(csv.DictReader(open(f"{out}/poses.csv")))
single = next((i + 1 for i, r in enumerate(rows) if r["confident"] == "true"), None)
print(f"tracked: first fix at scan {first['scans']} ({first['seconds']} s); single scan: first confident at scan {single}")
PY

echo
echo "== 9. the robot's own drive: 120 s with noise, dropped beams, people and things the map no longer holds"
"$mapkit" simulate --map apartment.yaml --duration 120 --seed 5 --noise-sigma 0.02 --dropout 0.03 --obstacles 0.3 \
    --vanished 0.3 --people 4 -o apartment_robot.mcap --force --quiet

echo
echo "== 10. fit the sensor to the first half of that drive (no ground truth read) and label its scans with the map"
"$mapkit" fit-sensor apartment_robot.mcap --map apartment.yaml --until 0.5 -o apartment_sensor.yaml --force --quiet
"$mapkit" label apartment_robot.mcap --map apartment.yaml --until 0.5 -o apartment_labelled --force --quiet

echo
echo "== 11. the full-pose network: a dataset with every heading, a short training (${DEMO_FULL_MIN:=3} min) with the"
echo "      fitted profile and the labelled first half, then the held-out second half with --method net, correlative"
echo "      and retrieval (the map rendered on a lattice, nothing trained)"
"$mapkit" synth --map apartment.yaml --scanner-from apartment_robot.mcap --n 50000 --seed 0 --heading uniform \
    -o apartment_ds_uniform --force --quiet
"$mapkit" train apartment_ds_uniform -o apartment_full.pt --time-budget-min "$DEMO_FULL_MIN" --fresh-poses \
    --sensor-profile apartment_sensor.yaml --real apartment_labelled --force --quiet
"$mapkit" export apartment_full.pt -o apartment_full.onnx --force
"$root/$VENV/bin/evaluate" apartment_robot.mcap --map apartment.yaml --model apartment_full.pt \
    --method net,correlative,retrieval --from 0.5 -o apartment_report_methods --force --quiet

intel="$root/../shared/data/intel"
if [ -f "$intel/intel_map.yaml" ]; then
    echo
    echo "== 12. the real Intel Research Lab from ../shared/data: clean its map, localize all 910 real scans, evaluate"
    "$mapkit" clean "$intel/intel_map.yaml" -o intel_clean.yaml --force
    "$mapkit" localize "$intel/intel.mcap" --map intel_clean.yaml -o intel_localized --force --quiet
    "$root/$VENV/bin/evaluate" "$intel/intel.mcap" --map intel_clean.yaml --method correlative -o intel_report --force --quiet
fi

echo
echo "demo done: everything is in $root/$out/; the evaluation reports are $root/$out/apartment_report/index.html"
echo "(the network) and $root/$out/apartment_report_correlative/index.html (the map alone; intel_report/ for the real lab);"
echo "apartment_report_methods/index.html compares the full-pose network with the correlative search and retrieval on the"
echo "held-out half of the robot's drive; apartment_sensor.png shows the fitted sensor profile"
echo "(also: *_before_after.png, apartment_ds/preview.png, apartment_model.curves.png, apartment_model.worst.png)"
