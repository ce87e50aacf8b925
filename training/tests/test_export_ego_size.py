"""The ego box the exporter writes into manifest.json (raster.ego_length_m, ego_width_m) is the
one the training data was drawn with, and the committed models carry it."""
import json
from pathlib import Path

from highway_env.vehicle.kinematics import Vehicle

from dap_train.export.onnx import EGO_LENGTH_M, EGO_WIDTH_M

ROOT = Path(__file__).resolve().parents[2]


def test_exporter_ego_box_is_highway_envs_vehicle():
    assert (EGO_LENGTH_M, EGO_WIDTH_M) == (float(Vehicle.LENGTH), float(Vehicle.WIDTH))


def test_committed_manifests_carry_the_ego_box():
    manifests = sorted((ROOT / "models").glob("*/manifest.json"))
    assert manifests
    for p in manifests:
        r = json.loads(p.read_text())["raster"]
        assert (r["ego_length_m"], r["ego_width_m"]) == (EGO_LENGTH_M, EGO_WIDTH_M), p
