"""The decisive DMC study's analysis (results/dmc-decisive/analyze.py) on synthetic runs:
the statistics against hand-computed values, and the plan's reading end to end."""

import importlib.util
import json
import math
import os

import numpy as np
import pytest

from .helpers import ROOT

spec = importlib.util.spec_from_file_location(
    "dmc_decisive_analyze", os.path.join(ROOT, "results", "dmc-decisive", "analyze.py"))
analyze = importlib.util.module_from_spec(spec)
spec.loader.exec_module(analyze)


def test_exact_permutation_p_by_hand():
    # A = [3, 4], B = [1, 2]: of the C(4, 2) = 6 splits only A's own reaches a difference
    # of 2; A = [2, 3], B = [1, 4]: differences of 0 or more in 4 of 6 splits.
    assert analyze.exact_p(np.array([3.0, 4.0]), np.array([1.0, 2.0])) == pytest.approx(1 / 6)
    assert analyze.exact_p(np.array([2.0, 3.0]), np.array([1.0, 4.0])) == pytest.approx(4 / 6)


def test_monte_carlo_permutation_p_approaches_the_exact_one_and_is_stratified():
    g = np.random.default_rng(1)
    a, b = g.normal(0.5, 0.1, (4, 1)), g.normal(0.4, 0.1, (4, 1))
    exact = analyze.exact_p(a[:, 0], b[:, 0])
    mc = analyze.permutation_p(a, b, permutations=40_000, seed=3)
    assert mc == pytest.approx(exact, abs=0.01)
    # Stratified: a task with a huge offset shared by both cells changes nothing.
    a2, b2 = np.hstack([a, a + 100]), np.hstack([b, b + 100])
    two = analyze.permutation_p(a2, b2, permutations=40_000, seed=3)
    both = analyze.permutation_p(np.hstack([a, a]), np.hstack([b, b]), permutations=40_000,
                                 seed=3)
    assert two == pytest.approx(both, abs=0.01)
    # The smallest p a Monte-Carlo test can give is 1 / (B + 1).
    big = analyze.permutation_p(np.full((5, 3), 1.0) + np.arange(5)[:, None] * 1e-3,
                                np.zeros((5, 3)), permutations=999, seed=0)
    assert big >= 1 / 1000 and big < 0.02


def test_holm_by_hand():
    adjusted, rejected = analyze.holm({"C1": 0.01, "C2": 0.04, "C3": 0.03})
    # sorted: C1 0.01 * 3 = 0.03; C3 0.03 * 2 = 0.06; C2 max(0.06, 0.04 * 1) = 0.06
    assert adjusted == pytest.approx({"C1": 0.03, "C3": 0.06, "C2": 0.06})
    assert rejected == {"C1": True, "C3": False, "C2": False}  # 0.03 > 0.05 / 2 stops it
    adjusted, rejected = analyze.holm({"C1": 0.2, "C2": 0.001, "C3": 0.02})
    assert rejected == {"C2": True, "C3": True, "C1": False}


def test_statistic_and_bootstrap_interval():
    a = np.array([[0.5, 0.7], [0.7, 0.9]])
    b = np.array([[0.4, 0.4], [0.4, 0.4]])
    assert analyze.statistic(a, b) == pytest.approx(((0.6 - 0.4) + (0.8 - 0.4)) / 2)
    lo, hi = analyze.bootstrap_ci(a, b, reps=4000)
    assert 0.2 - 1e-9 <= lo < 0.3 < hi <= 0.4 + 1e-9  # T lies in [0.2, 0.4]


def write_run(root, task, cell, seed, returns):
    d = os.path.join(root, task, cell, f"seed{seed}")
    os.makedirs(d)
    frames = np.linspace(10_000, 250_000, len(returns)).astype(int)
    with open(os.path.join(d, "evals.jsonl"), "w") as f:
        for fr, r in zip(frames, returns):
            f.write(json.dumps({"step": int(fr) // 2, "frame": int(fr), "eval/return": r}) + "\n")
    with open(os.path.join(d, "summary.json"), "w") as f:
        json.dump({"wall_seconds": 3600.0}, f)
    with open(os.path.join(d, "meta.json"), "w") as f:
        json.dump({"cpu": "AMD EPYC (avx2)"}, f)


def test_the_plans_reading_end_to_end_on_synthetic_runs(tmp_path):
    """IRA without GAG far above the rest, the paper's IRA level with TD3: C2 and C3
    rejected, C1 not; the README recommends ira_nogag. A cut-short study applies no rule."""
    g = np.random.default_rng(0)
    level = {"ira": 400, "ira_nogag": 700, "td3": 400, "td3-d1": 400}
    root = str(tmp_path / "runs")
    for task in analyze.TASKS:
        for cell, mu in level.items():
            for seed in analyze.SEEDS:
                final = mu + g.normal(0, 30)
                write_run(root, task, cell, seed, list(np.linspace(50, final, 25)))
    runs = analyze.collect(root)
    assert len(runs) == 120 and analyze.balanced_seeds(runs) == 10
    r = runs[("walker-walk", "td3", 3)]
    # the score: the mean of the last 10 of 25 evaluations, / 1000
    assert r["return_250k"] * 1000 == pytest.approx(
        json.loads(open(os.path.join(root, "walker-walk/td3/seed3/evals.jsonl"))
                   .read().splitlines()[-1])["eval/return"])
    result = analyze.analyse(runs, 10, permutations=5000, reps=1000)
    tests = result["tests"]["score"]
    assert tests["C2"]["rejected"] and tests["C3"]["rejected"] and not tests["C1"]["rejected"]
    assert tests["C2"]["T"] > 0.2 and tests["C2"]["p"] == pytest.approx(1 / 5001)
    assert tests["C2"]["poi"][0] == pytest.approx(1.0)
    text = "\n".join(analyze.reading(result))
    assert "recommends `:ira_nogag`" in text and "was not shown to score above TD3" in text
    out = str(tmp_path / "report")
    analyze.write_report(runs, result, 10, out, root)
    for name in ("runs.csv", "per_task.md", "tests.md", "aggregates.md", "reading.md",
                 "compute.md", "curves_walker-walk.png"):
        assert os.path.exists(os.path.join(out, name)), name
    assert "recommends `:ira_nogag`" in open(os.path.join(out, "reading.md")).read()
    # Cut short: seed 7 of one cell missing leaves seeds 0-6; no rule is applied.
    del runs[("quadruped-run", "td3-d1", 7)]
    assert analyze.balanced_seeds(runs) == 7
    analyze.write_report(runs, analyze.analyse(runs, 7, permutations=500, reps=200), 7, out)
    text = open(os.path.join(out, "reading.md")).read()
    assert "Cut short at 7 seeds" in text and "recommends" not in text
    assert math.isfinite(analyze.statistic(analyze.matrix(runs, "ira", "score", 7),
                                           analyze.matrix(runs, "td3", "score", 7)))


def test_a_run_short_of_250k_frames_is_not_complete_and_a_failed_one_scores_0(tmp_path):
    root = str(tmp_path)
    write_run(root, "cheetah-run", "ira", 0, [1.0] * 24)
    rows = open(os.path.join(root, "cheetah-run/ira/seed0/evals.jsonl")).read().splitlines()
    with open(os.path.join(root, "cheetah-run/ira/seed0/evals.jsonl"), "w") as f:
        f.write("\n".join(rows[:-1]) + "\n")  # the last evaluation not yet written
    assert analyze.run_endpoints(os.path.join(root, "cheetah-run/ira/seed0")) is None
    os.makedirs(os.path.join(root, "cheetah-run/ira/seed1"))
    open(os.path.join(root, "cheetah-run/ira/seed1/FAILED"), "w").close()
    failed = analyze.run_endpoints(os.path.join(root, "cheetah-run/ira/seed1"))
    assert failed["score"] == 0.0 and failed["failed"]
