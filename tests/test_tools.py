"""tools/report.py and tools/sweep.py on synthetic run directories."""

import json
import os
import subprocess
import sys

import pytest

from .helpers import ROOT


def fake_run(root, task, method, seed, returns, wall_per_eval=10.0, backend=None):
    d = root / task / method / f"seed{seed}"
    d.mkdir(parents=True)
    domain, tsk = task.split("-")
    config = {"env": {"domain": domain, "task": tsk}, "algorithm": method.split("-")[0],
              "score_last_evals": 2}
    if backend is not None:  # runs from before agent.backend existed have none
        config["agent"] = {"backend": backend}
    (d / "config.json").write_text(json.dumps(config))
    (d / "meta.json").write_text(json.dumps({"seed": seed}))
    with open(d / "evals.jsonl", "w") as f:
        for i, r in enumerate(returns):
            f.write(json.dumps({"step": 5000 * (i + 1), "frame": 10000 * (i + 1),
                                "eval/return": r, "eval/head_q": r / 10,
                                "eval/head_mc_return": r / 12,
                                "wall": wall_per_eval * (i + 1)}) + "\n")
        f.write('{"step": 99, "fra')  # a torn last line, as a killed run leaves
    return d


def test_report_tables_and_plots(tmp_path):
    root = tmp_path / "runs"
    for seed in range(3):
        fake_run(root, "cheetah-run", "td3", seed, [10, 20, 30 + seed, 40 + seed])
        fake_run(root, "cheetah-run", "ira", seed, [10, 30, 50, 60 + 2 * seed])
        fake_run(root, "walker-walk", "td3", seed, [100, 200, 300, 300])
        fake_run(root, "walker-walk", "ira", seed, [100, 150, 200, 250], wall_per_eval=5.0,
                 backend="native")
    fake_run(root, "cheetah-run", "ira", 9, [10, 20])  # in progress: left out below
    out = tmp_path / "report"
    p = subprocess.run([sys.executable, "tools/report.py", str(root), "--out", str(out),
                        "--reps", "200", "--at", "20000,40000,90000", "--min_frames=40000"],
                       cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    lead = (out / "README.md").read_text()
    assert lead.index("Return at fixed frames") < lead.index("Score (the paper's table form)")
    assert "here the last 50% of each run's frames" in lead  # last 2 of 4 evaluations
    listed = (out / "runs.md").read_text()
    assert "ira/seed9`: 20,000 frames so far" in listed and listed.count("40,000 frames,") == 12
    table = (out / "table.md").read_text()
    # cheetah: ira scores (50+60)/2, (50+62)/2, (50+64)/2 -> mean 56, std sqrt(2/3)
    assert "56.0 +- 0.8 (n=3) **" in table
    assert "36.0 +- 0.8 (n=3)" in table  # td3: (30+40)/2 .. (32+42)/2
    # normalised average: ira best on cheetah (100), worst on walker (0) -> 50 each
    assert "| Avg (normalized) | 50.0 | 50.0 |" in table
    for name in ("aggregates.png", "curves_cheetah-run.png", "curves_walker-walk.png",
                 "overestimation.png", "runtime.md", "aggregates.md", "table.csv"):
        assert (out / name).stat().st_size > 0, name
    at = (out / "at_frames.md").read_text()
    # ira on cheetah at 40k frames: 60, 62, 64 -> 62 +- 1.6; td3 at 20k: 20 for every seed
    assert "| cheetah-run | 40,000 | 62.0 +- 1.6 (n=3) | 41.0 +- 0.8 (n=3) |" in at
    assert "| walker-walk | 20,000 | 150.0 +- 0.0 (n=3) | 200.0 +- 0.0 (n=3) |" in at
    assert "90,000" not in at  # no run reached it
    anchors = (out / "anchors_at_frames.md").read_text()
    # SAC[h] on cheetah-run: 310.1 at 100k frames, 594.5 at 500k (results/anchors)
    assert "| cheetah-run | SAC[h] | - | - | - |" in anchors  # all three frames below 100k
    assert "| walker-walk | PPO[CleanRL; no action repeat] | - | - | - |" in anchors
    runtime = (out / "runtime.md").read_text()
    # 40 s per 40k frames -> 1000 s per 1M frames; never averaged across backends or tasks
    assert "| cheetah-run | ira | torch | 0.28 +- 0.00 | 3 |" in runtime
    assert "| walker-walk | ira | native | 0.14 +- 0.00 | 3 |" in runtime


def test_report_aggregates_only_tasks_every_method_has(tmp_path):
    root = tmp_path / "runs"
    for seed in range(2):
        fake_run(root, "cheetah-run", "td3", seed, [10, 20, 30, 40])
        fake_run(root, "cheetah-run", "ira", seed, [10, 30, 50, 60])
        fake_run(root, "walker-walk", "td3", seed, [100, 200, 300, 300])  # no ira yet
    fake_run(root, "cheetah-run", "ira", 2, [10, 30, 50, 60])  # a third ira seed counts too
    out = tmp_path / "report"
    p = subprocess.run([sys.executable, "tools/report.py", str(root), "--out", str(out),
                        "--reps", "100", "--no_anchors"], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    # walker would give td3 a normalised 100 that ira cannot have: only cheetah counts
    assert "| Avg (normalized; tasks left out (not every method has runs): walker-walk) | " \
        "100.0 | 0.0 |" in (out / "table.md").read_text()
    agg = (out / "aggregates.md").read_text()
    assert "tasks: cheetah-run; seeds per task: ira 3, td3 2;" in agg
    assert "tasks left out (not every method has runs): walker-walk" in agg
    assert "| td3 | 0.035 [" in agg  # (30+40)/2 / 1000, walker's 300 not mixed in


def test_report_aggregates_say_when_seeds_were_cut(tmp_path):
    """A method with 3 seeds on one task and 1 on the other counts 1 per task: its row says
    so, and gives no interval (every resample of 1 seed per task is the same)."""
    root = tmp_path / "runs"
    for seed in range(2):
        for task in ("cheetah-run", "walker-walk"):
            fake_run(root, task, "td3", seed, [10, 20, 30, 40 + 20 * seed])
    for seed in range(3):
        fake_run(root, "cheetah-run", "ira", seed, [10, 30, 50, 60 + seed])
    fake_run(root, "walker-walk", "ira", 0, [10, 30, 70, 90])
    out = tmp_path / "report"
    p = subprocess.run([sys.executable, "tools/report.py", str(root), "--out", str(out),
                        "--reps", "100", "--no_anchors"], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    agg = (out / "aggregates.md").read_text()
    assert "seeds per task: ira 1, td3 2." in agg
    # ira's seed 0: scores (50 + 60) / 2 and (70 + 90) / 2 -> IQM of 0.055, 0.080 = 0.0675
    (row,) = [r for r in agg.splitlines() if r.startswith("| ira")]
    assert row.startswith("| ira (its first 1 of up to 3 seeds) | 0.068 [no interval: 1 seed]")
    (row,) = [r for r in agg.splitlines() if r.startswith("| td3")]
    # td3's scores 0.035 and 0.045 on each task: an interval between them
    assert row.startswith("| td3 | 0.040 [0.035, 0.045] | ")


def test_report_leaves_out_an_ablation_not_the_tasks(tmp_path):
    """IRA and TD3 on two tasks, an ablation on one: the aggregates keep both tasks and
    leave the ablation out, saying so; the same command twice gives the same CIs."""
    root = tmp_path / "runs"
    for seed in range(2):
        for task in ("cheetah-run", "walker-walk"):
            fake_run(root, task, "td3", seed, [10, 20, 30, 40 + seed])
            fake_run(root, task, "ira", seed, [10, 30, 50, 60 + seed])
        fake_run(root, "cheetah-run", "ira-nogag", seed, [10, 30, 50, 90])
    texts = []
    for i in range(2):
        out = tmp_path / f"report{i}"
        p = subprocess.run([sys.executable, "tools/report.py", str(root), "--out", str(out),
                            "--reps", "100", "--no_anchors"], cwd=ROOT, capture_output=True,
                           text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        assert "Warning" not in p.stderr, p.stderr[-2000:]
        texts.append((out / "aggregates.md").read_text())
    assert texts[0] == texts[1]  # the bootstrap is seeded
    assert "tasks: cheetah-run, walker-walk;" in texts[0]
    assert "methods left out (not run on every task): ira-nogag" in texts[0]
    assert "| ira-nogag |" not in texts[0]
    # The best mark goes to the best mean of the task, in the average's scope or not:
    # ira-nogag (score (50 + 90) / 2) on cheetah-run, ira ((50 + 60.5) / 2) on walker-walk.
    table = (tmp_path / "report0" / "table.md").read_text().splitlines()
    (cheetah,) = [r for r in table if r.startswith("| cheetah-run")]
    (walker,) = [r for r in table if r.startswith("| walker-walk")]
    assert cheetah.count("**") == 1 and "70.0 +- 0.0 (n=2) **" in cheetah
    assert walker.count("**") == 1 and "55.2 +- 0.2 (n=2) **" in walker


def test_report_overestimation_methods(tmp_path):
    root = tmp_path / "runs"
    fake_run(root, "cheetah-run", "td3-d1", 0, [10, 20, 30, 40])
    fake_run(root, "cheetah-run", "ira", 0, [10, 30, 50, 60])
    args = [sys.executable, "tools/report.py", str(root), "--reps", "50", "--no_anchors"]
    p = subprocess.run([*args, "--out", str(tmp_path / "a"), "--overestimation=td3-d1,ira"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert (tmp_path / "a" / "overestimation.png").stat().st_size > 0
    over = (tmp_path / "a" / "overestimation.md").read_text()
    assert "| cheetah-run | ira | +20.0 % | 1 | 30,000-40,000 |" in over  # Q = r/10, MC = r/12
    # An older run without eval/head_* keys: its values come from replay_mcap's values.jsonl.
    d = fake_run(root, "cheetah-run", "td3-d1", 1, [10, 20, 30, 40])
    rows = [json.loads(x) for x in (d / "evals.jsonl").read_text().splitlines()[:-1]]
    (d / "evals.jsonl").write_text("".join(
        json.dumps({k: v for k, v in r.items() if not k.startswith("eval/head")}) + "\n"
        for r in rows))
    (d / "values.jsonl").write_text("".join(json.dumps(
        {"step": r["step"], "index": 0, "head_q": 2.0, "head_mc_return": 1.0}) + "\n"
        for r in rows))
    p = subprocess.run([*args, "--out", str(tmp_path / "c"), "--overestimation=td3-d1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    # seed 0: +20 %, seed 1: +100 % -> +60 % over both
    assert "| cheetah-run | td3-d1 | +60.0 % | 2 |" in \
        (tmp_path / "c" / "overestimation.md").read_text()
    p = subprocess.run([*args, "--out", str(tmp_path / "b"), "--overestimation=td3d1,ira"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode != 0
    assert p.stderr.strip().splitlines()[-1] == (
        "error: --overestimation names td3d1, which no run has: choose from ira, td3-d1")


def test_report_ira_diagnostics_from_metrics(tmp_path):
    root = tmp_path / "runs"
    for seed, share in ((0, 0.2), (1, 0.4)):
        d = fake_run(root, "cheetah-run", "ira", seed, [10, 20, 30, 40])
        with open(d / "metrics.jsonl", "w") as f:
            for i in range(20):  # the last 10 % of 20 rows: the last 2
                f.write(json.dumps({"step": 1000 * i, "frame": 2000 * i, "train/td_loss": 1.0,
                                    "ira/opt_is_nearest": share if i >= 18 else 0.9,
                                    "train/mu": 1.0 - i / 20}) + "\n")
    fake_run(root, "cheetah-run", "td3", 0, [10, 20, 30, 40])  # no metrics: no row
    out = tmp_path / "report"
    p = subprocess.run([sys.executable, "tools/report.py", str(root), "--out", str(out),
                        "--reps", "50", "--no_anchors"], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    table = (out / "diagnostics.md").read_text().splitlines()
    header = [c.strip() for c in table[2].strip("|").split("|")]
    [row] = [[c.strip() for c in ln.strip("|").split("|")] for ln in table[4:]]
    values = dict(zip(header, row))
    assert values["method"] == "ira" and values["seeds"] == "2"
    assert values["ira/opt_is_nearest"] == "0.3"  # (0.2 + 0.4) / 2 over the tail
    assert values["train/mu"] == "0.075"  # mean of 1 - 18/20 and 1 - 19/20
    assert values["ira/distance_mean"] == "nan"  # not logged
    assert (out / "diagnostics_cheetah-run.png").stat().st_size > 0


def test_report_refuses_empty_input(tmp_path):
    p = subprocess.run([sys.executable, "tools/report.py", str(tmp_path), "--out",
                        str(tmp_path / "o")], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode != 0 and "no runs" in p.stderr


def test_sweep_status_shows_each_runs_progress(tmp_path):
    root = tmp_path / "sweep"
    # seed 0 finished (summary.json at the budget); seed 1 stopped after two evaluations,
    # 5000 steps apart and 100 s apart -> 50 steps/s, 10000 steps left -> 200 s
    d = fake_run(root, "cheetah-run", "td3", 0, [10, 20, 30, 40])
    (d / "summary.json").write_text(json.dumps({"step": 20000}))
    fake_run(root, "cheetah-run", "td3", 1, [10, 20], wall_per_eval=100.0)
    p = subprocess.run([sys.executable, "tools/sweep.py", f"--root={root}", "--tasks=cheetah",
                        "--algorithms=td3", "--seeds=0,1,2", "--num_steps=20000", "--status"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    lines = {ln.split()[0]: ln.split()[1:] for ln in p.stdout.splitlines()[1:]}
    assert lines["cheetah-run/td3/seed0"] == ["finished", "20,000", "40,000", "40.0"]
    assert lines["cheetah-run/td3/seed1"] == ["stopped", "10,000", "20,000", "20.0", "50.0",
                                              "3", "min"]  # 200 s (not "0.1 h")
    assert lines["cheetah-run/td3/seed2"] == ["not", "started"]
    assert not (root / "cheetah-run" / "td3" / "seed2").exists()  # nothing was started


def test_sweep_skips_finished_runs(tmp_path):
    root = tmp_path / "sweep"
    args = [sys.executable, "tools/sweep.py", f"--root={root}", "--tasks=cheetah,walker",
            "--algorithms=td3,ira", "--seeds=0,1", "--num_steps=1000", "--dry_run",
            "--variant=:", "--variant=k5:ira.k=5"]
    p = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines()[0] == "16 runs, 0 finished, 0 running elsewhere, 16 to run"
    assert "--config.ira.k=5" in p.stdout and "walker-walk/ira-k5/seed1" in p.stdout
    done = root / "cheetah-run" / "td3" / "seed0"
    done.mkdir(parents=True)
    (done / "summary.json").write_text(json.dumps({"step": 1000}))
    p = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.stdout.splitlines()[0] == "16 runs, 1 finished, 0 running elsewhere, 15 to run"
    assert f"--workdir={done} " not in p.stdout


@pytest.mark.parametrize("flag", ["--status", "--dry_run", "--backend=ray", "--threads=2"])
def test_sweep_flags_after_the_double_dash_are_refused(tmp_path, flag):
    p = subprocess.run([sys.executable, "tools/sweep.py", f"--root={tmp_path}", "--dry_run",
                        "--", "--device=cpu", flag], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode != 0 and p.stderr.strip().count("\n") == 0, p.stderr
    assert f"{flag} is a flag of tools/sweep.py" in p.stderr and "before the --" in p.stderr
    assert not os.listdir(tmp_path)


def test_time_left_has_minutes_below_an_hour():
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    import sweep

    assert [sweep.time_left(s) for s in (0, 20, 200, 3599, 3600, 12_600, float("inf"))] == [
        "0 min", "1 min", "3 min", "60 min", "1.0 h", "3.5 h", "?"]


@pytest.mark.parametrize("bad", ["--tasks=cheeta"])
def test_sweep_rejects_unknown_task(tmp_path, bad):
    p = subprocess.run([sys.executable, "tools/sweep.py", f"--root={tmp_path}", bad,
                        "--dry_run"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "unknown task" in p.stderr
    assert not os.listdir(tmp_path)


def test_anchors_at_frames_interpolates_between_published_frames():
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    import report

    header, rows = report.anchors_at_table({"cheetah-run": {}}, [100_000, 300_000, 2_000_000])
    sac = next(r for r in rows if r[1] == "SAC[h]")
    # published: 310.1 at 100k and 594.5 at 500k frames -> exact, halfway (452.3), outside
    assert sac == ["cheetah-run", "SAC[h]", "310", "~452", "-"]
    assert header[2:] == ["100,000", "300,000", "2,000,000"]


def test_ppo_anchors_are_overlaid_at_one_million_frames():
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    import report

    _, rows = report.anchors_at_table({"walker-walk": {}}, [500_000, 1_000_000])
    ppo = next(r for r in rows if r[1].startswith("PPO[CleanRL"))
    assert ppo[2:] == ["-", "393"]  # results/anchors/ppo_published.csv: 392.51 at 1M


def test_sweep_budgets_per_algorithm(tmp_path):
    base_args = [sys.executable, "tools/sweep.py", f"--root={tmp_path}", "--tasks=cheetah",
                 "--algorithms=sac,ppo,td3", "--seeds=0", "--dry_run"]
    p = subprocess.run([*base_args, "--num_steps=sac:125000,ppo:500000,1000"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    lines = [ln for ln in p.stdout.splitlines() if "-m ira.main" in ln]
    assert len(lines) == 3
    assert "configs/cheetah.py:sac" in lines[0] and "--config.num_steps=125000" in lines[0]
    assert "configs/cheetah.py:ppo" in lines[1] and "--config.num_steps=500000" in lines[1]
    assert "configs/cheetah.py:td3" in lines[2] and "--config.num_steps=1000 " in lines[2]
    p = subprocess.run([*base_args, "--num_steps=sac:125000"], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode != 0 and "no budget for ppo, td3" in p.stderr


def test_report_from_a_manifest_names_methods_as_it_says(tmp_path):
    """--manifest: the runs a study's manifest lists, each under its row's method (not its
    directory's name), one run under two names; --methods / --tasks keep a subset; the tables
    equal those of the same runs under directories named as the methods."""
    home, named = tmp_path / "home", tmp_path / "named"
    rows = ["# a comment line", "method,run,source"]
    for seed in range(2):
        for task, cell, method, returns in (
                ("cheetah-run", "td3-torch", "td3", [10, 20, 30 + seed, 40 + seed]),
                ("cheetah-run", "ira-native-fp32", "ira", [10, 30, 50, 60 + 2 * seed]),
                ("walker-walk", "td3-torch", "td3", [100, 200, 300, 300 + seed])):
            backend = "native" if method == "ira" else None
            d = fake_run(home, task, cell, seed, returns, backend=backend)
            fake_run(named, task, method, seed, returns, backend=backend)
            rows.append(f"{method},{d},runs/x/{task}/{method}/seed{seed}")
            if method == "ira":  # the same runs read as a second cell
                fake_run(named, task, "ira-again", seed, returns, backend=backend)
                rows.append(f"ira-again,{d},")
    manifest = tmp_path / "manifest.csv"
    manifest.write_text("\n".join(rows) + "\n")

    def report(out, *args):
        p = subprocess.run([sys.executable, "tools/report.py", *args, "--out", str(out),
                            "--reps", "50", "--no_anchors", "--at", "20000,40000"],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        return out

    a = report(tmp_path / "a", "--manifest", str(manifest))
    b = report(tmp_path / "b", str(named))
    for name in ("table.md", "at_frames.md", "aggregates.md", "runtime.md", "README.md"):
        assert (a / name).read_text() == (b / name).read_text(), name
    table = (a / "table.md").read_text()
    assert "| task | ira | ira-again | td3 |" in table and "native-fp32" not in table
    seeds = (a / "seeds.md").read_text()  # every run's own values, two decimals
    assert "| cheetah-run | ira | 1 | 56.00 | 30.00 | 62.00 | `" in seeds  # last 2 of 4
    assert "| cheetah-run | ira-again | 1 | 56.00 | 30.00 | 62.00 | `" in seeds
    listed = (a / "runs.md").read_text()
    assert listed.count(" as `ira`") == 2 and listed.count(" as `ira-again`") == 2
    assert "ira-native-fp32/seed0` as `ira-again`: 40,000 frames" in listed
    c = report(tmp_path / "c", "--manifest", str(manifest), "--methods", "td3",
               "--tasks", "walker-walk")
    assert "| task | td3 |" in (c / "table.md").read_text()
    assert (c / "runs.md").read_text().count(" as `td3`") == 2
    assert "cheetah-run" not in (c / "table.md").read_text()

    bad = tmp_path / "bad.csv"
    for text, message in (("task,run\nx,y\n", "the header must be method,run,source"),
                          (f"method,run,source\nira,{tmp_path / 'nowhere'},\n",
                           "is not a run directory")):
        bad.write_text(text)
        p = subprocess.run([sys.executable, "tools/report.py", "--manifest", str(bad),
                            "--out", str(tmp_path / "d")],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert p.returncode != 0 and message in p.stderr, p.stderr[-2000:]
    p = subprocess.run([sys.executable, "tools/report.py", "--out", str(tmp_path / "e")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode != 0 and "--manifest" in p.stderr
    # the provenance table names each method's update path and flags the mixed task
    p = subprocess.run([sys.executable, "tools/manifest.py", str(manifest)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "| cheetah-run | ira | 0, 1 | native fp32 | not recorded |" in p.stdout
    assert "| walker-walk | td3 | 0, 1 | PyTorch | not recorded |" in p.stdout
    assert "- cheetah-run: PyTorch: td3; native: ira, ira-again" in p.stdout
    assert "- walker-walk" not in p.stdout  # one update path there


def bench_references():
    """Every `bench/...` path in the repository's Markdown, Python, C and text files (and
    `archive/...` and bare `name.log` in bench/'s own Markdown), with the file it is in.
    The archive's old outputs (records: their logs, JSON and Markdown tables) keep the
    paths they were written with."""
    import re

    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard",
                             "*.md", "*.py", "*.c", "*.txt", "*.sh"],
                            cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    pattern = re.compile(r"(?<![\w/.-])bench/[\w./*<>-]*[\w*>]")
    relative = re.compile(r"(?<![\w/.-])archive/[\w./*<>-]*[\w*>]")
    bare = re.compile(r"`((?:\.\./)?[\w.-]+\.(?:json|log|md|py|c))[`']")
    refs = []
    for name in listed:
        if name.startswith("bench/archive/") and name.endswith(".md") and not name.endswith(
                "README.md"):
            continue  # an old output table: a record
        if not os.path.isfile(os.path.join(ROOT, name)):  # deleted, not yet committed
            continue
        text = open(os.path.join(ROOT, name), encoding="utf-8", errors="replace").read()
        for m in pattern.finditer(text):
            refs.append((name, m.group(0)))
        if name.startswith("bench/") and name.endswith(".md"):  # relative to its folder
            here = os.path.dirname(name)
            for m in relative.finditer(text):
                refs.append((name, os.path.join(here, m.group(0))))
            for m in bare.finditer(text):  # `update.json` in bench/README.md's table
                refs.append((name, os.path.normpath(os.path.join(here, m.group(1)))))
    return refs


def test_every_bench_path_mentioned_exists():
    refs = bench_references()
    assert len(refs) > 100  # the scan finds the references (README, WORKSPACE, bench's own)
    assert ("README.md", "bench/README.md") in refs
    import glob

    # a template (`bench/knn_isa_<cpu>.log`) names no file; a glob must match at least one
    missing = sorted({f"{name}: {path}" for name, path in refs if "<" not in path
                      and not glob.glob(os.path.join(ROOT, path))})
    assert not missing, "paths that point at no file:\n" + "\n".join(missing)


def test_bench_entry_point_lists_the_suite_and_stamps_outputs(tmp_path):
    p = subprocess.run([sys.executable, "-m", "bench", "list"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    for name, script in (("update", "tools/bench.py"), ("loop", "bench/loop_overhead.py"),
                         ("bitcheck", "bench/bitcheck_runs.py")):
        assert any(line.split()[:2] == [name, script] for line in p.stdout.splitlines())
    for line in p.stdout.splitlines():  # every script the suite names is there
        if line and not line.startswith(" "):
            assert os.path.exists(os.path.join(ROOT, line.split()[1])), line
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_suite",
                                                  os.path.join(ROOT, "bench", "__main__.py"))
    suite = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(suite)
    st = {"commit": "abc", "cpu": "X", "command": "python -m bench run x", "date": "d"}
    js, md, other = tmp_path / "o.json", tmp_path / "o.md", tmp_path / "o.csv"
    js.write_text(json.dumps({"rows": [1]}))
    md.write_text("| a |\n")
    other.write_text("a\n")
    assert suite.outputs(["--out", str(js), "--md=" + str(md), "--x", "y"]) == [str(js), str(md)]
    assert suite.stamp_file(str(js), st) == str(js)
    assert json.loads(js.read_text()) == {"stamp": st, "rows": [1]}
    suite.stamp_file(str(md), st)
    assert md.read_text().startswith("Stamp: commit `abc`, CPU X") and md.read_text().endswith(
        "| a |\n")
    assert suite.stamp_file(str(other), st) == str(other) + ".stamp.json"


def test_bench_run_stamps_and_leaves_the_environment_alone(tmp_path):
    """`python -m bench run` on a real (short) benchmark: the stamp line first, the log, and
    no MUJOCO_GL of its own in the benchmark's environment (ira would take it for the
    user's choice)."""
    log = tmp_path / "help.log"
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    p = subprocess.run([sys.executable, "-m", "bench", "run", "--log", str(log), "memory",
                        "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env=env)
    assert p.returncode == 0, p.stderr
    first, *rest = p.stdout.splitlines()
    st = json.loads(first.removeprefix("# stamp: "))
    assert set(st) == {"commit", "cpu", "command", "date"} and len(st["commit"]) >= 40
    assert st["command"] == f"python -m bench run --log {log} memory --help"
    assert "usage: bench_memory.py" in "\n".join(rest)
    assert log.read_text().splitlines()[0] == first
    probe = subprocess.run(
        [sys.executable, "-c", "import importlib.util, os, sys; sys.argv = ['x']; "
         "spec = importlib.util.spec_from_file_location('m', 'bench/__main__.py'); "
         "m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m); "
         "m.stamp([]); print(os.environ.get('MUJOCO_GL'))"],
        cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)
    assert probe.stdout.strip() == "None", probe.stderr


def test_sacct_errors_without_accounting_are_one_note():
    # In a child process: submitit binds its log handlers to sys.stdout/sys.stderr at
    # import, which inside pytest are capture buffers that are closed later.
    code = """
import logging
from tools import sweep_backends
f = sweep_backends.quiet_sacct()
assert sweep_backends.quiet_sacct() is f  # installed once
log = logging.getLogger("submitit")
log.warning("Job 8_0 started")  # other warnings pass
for call in (1, 2, 3):
    log.warning(f"Call #{call} - Bypassing sacct error Command 'sacct' returned non-zero "
                "exit status 1., status may be inaccurate.")
"""
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.count("note: sacct fails here") == 1
    assert "Bypassing" not in p.stdout + p.stderr
    assert "Job 8_0 started" in p.stdout + p.stderr
