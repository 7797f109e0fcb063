"""The closed-loop comparison table: drivers paired with the torch reference on the same seeds."""
import json
import os

from ppgeo_sim import report


def _episodes(folder, rows):
    os.makedirs(folder)
    base = {"outcome": "timeout", "distance_m": 10.0, "mean_speed_mps": 1.0, "mean_abs_lateral_m": 0.1,
            "mean_abs_steer_vs_expert": 0.05}
    with open(os.path.join(folder, "episodes.jsonl"), "w") as f:
        for driver, seed, rc in rows:
            f.write(json.dumps(dict(base, driver=driver, seed=seed, route_completion=rc)) + "\n")


def test_compare_pairs_each_driver_with_torch_on_the_same_seeds(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    # the daemon listed first: the table still puts torch first in each policy
    _episodes(a, [("daemon-lockstep-int8", 1000, 0.50), ("daemon-lockstep-int8", 1001, 0.30),
                  ("torch", 1000, 0.40), ("torch", 1001, 0.40)])
    _episodes(b, [("daemon-lockstep-fp32", 1001, 0.40), ("daemon-lockstep-fp32", 1000, 0.40)])
    md, rows = report.compare([("ppgeo", a), ("ppgeo", b)])
    assert [(p, d) for p, d, _ in rows] == [("ppgeo", "torch"), ("ppgeo", "daemon-lockstep-fp32"),
                                           ("ppgeo", "daemon-lockstep-int8")]
    lines = {line.split(" | ")[1]: line for line in md.splitlines()[2:]}
    # int8: +10 and -10 points against torch's 0.40 on each seed: mean 0, sd 10
    assert "| 0.400 ± 0.100 | +0.0 ± 10.0 |" in lines["daemon-lockstep-int8"]
    # fp32 from another folder, seeds in another order: paired by seed, 0 on both
    assert "| +0.0 ± 0.0 |" in lines["daemon-lockstep-fp32"]
    assert "| 0.400 ± 0.000 | - |" in lines["torch"]
    assert "Against" not in md  # one policy: nothing to set against it
    report.plot_compare(str(tmp_path / "c.png"), rows, "t")
    assert os.path.getsize(tmp_path / "c.png") > 1000


def test_compare_sets_each_policy_against_the_first_on_the_same_maps(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    _episodes(a, [("torch", 1000, 0.50), ("torch", 1001, 0.30), ("torch", 1002, 0.20)])
    # seed 1003 has no counterpart in the first policy: left out of the pairing
    _episodes(b, [("torch", 1002, 0.20), ("torch", 1001, 0.10), ("torch", 1000, 0.60), ("torch", 1003, 0.9),
                  ("daemon-lockstep-fp32", 1000, 0.1)])
    md, _ = report.compare([("ppgeo", a), ("random", b)])
    against = md.split("Against ppgeo")[1]
    # +10, -20, 0 points: mean -3.3, population sd 12.5; one map better, one worse, one equal
    assert "| random | torch | 3 | -3.3 ± 12.5 | 1 / 1 / 1 |" in against
    # the fp32 daemon has no ppgeo counterpart: no line for it
    assert "daemon-lockstep-fp32" not in against
