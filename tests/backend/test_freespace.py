"""``mapreview eval freespace``: the floor's free run in the driving path, from floor masks alone."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from backend.cli import main
from backend.evaluate_perception import free_run, read_floor_truth


def test_the_free_run_is_the_median_path_column_up_to_the_first_real_stop():
    floor = np.zeros((200, 300), bool)
    floor[100:] = True  # the floor reaches mid-image: a run of 0.5
    assert free_run(floor) == pytest.approx(0.5)
    floor[197:] = False  # an unlabelled border of 3 rows (1.5 %) stops it at the bottom
    assert free_run(floor) == 0.0
    assert free_run(floor, min_stop=0.02) == pytest.approx(0.5)  # a stop must be 4 rows high
    floor[197:] = True
    floor[150:160, 100:200] = False  # a box in the path's columns, its foot 40 rows up
    assert free_run(floor) == pytest.approx(0.2)
    floor[150:160, 100:160] = True  # now in under half of the path's columns: the median passes it
    assert free_run(floor) == pytest.approx(0.5)
    ignore = np.zeros_like(floor)
    ignore[150:160] = True  # what is not judged neither stops the run
    floor[150:160, 100:200] = False
    assert free_run(floor, ignore) == pytest.approx(0.5)
    assert free_run(np.ones((10, 10), bool)) == 1.0


@pytest.mark.realdata
def test_eval_freespace_on_floor_masks(shared_data, tmp_path, capsys):
    out = tmp_path / "fs.json"
    assert main(["eval", "freespace", str(shared_data / "floorseg"), "--stride", "17", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["images"] == 3 and r["preset"] == "classical"
    rows = r["per_image"]
    assert r["mean_abs_error"] == pytest.approx(np.mean([abs(x["predicted"] - x["true"]) for x in rows]))
    assert sorted(r["per_group"]) == sorted({x["group"] for x in rows}) and 0 <= r["blocked_f1"] <= 1
    for x in rows:  # the truth's run, from its mask and ignore mask alone
        stem = x["image"].rsplit(".", 1)[0]
        truth, ignore = read_floor_truth(shared_data / "floorseg", stem, cv2.imread(
            str(shared_data / "floorseg" / "images" / x["image"])).shape[:2])
        assert x["true"] == pytest.approx(free_run(truth, ignore)) and 0 <= x["predicted"] <= 1
    assert "MAE" in capsys.readouterr().out
