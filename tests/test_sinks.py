"""The Rerun and MCAP sinks, read back with their own readers; resume; the 3D scene."""

import copy
import glob
import json
import os
import re
import shutil
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
import torch

from ira import configlib, sinks
from ira.configlib import ConfigError
from ira.logger import Clock, EpisodeRecord, Sink
from ira.sinks import mcap_sink, scene, settings
from ira.sinks.rerun_sink import segments

from .helpers import ROOT, tiny_config
from .test_alh import SMALL as ALH_SMALL
from .test_mbpo import SMALL as MBPO_SMALL

# A tiny IRA run: evaluations at steps 100 and 200 (rendered at the first only, as
# render.every_evals=2), checkpoints at 100 and 200, 25-step episodes on cartpole.
RUN = dict(num_steps=200, eval_every=100, checkpoint_every=100)
EPISODE = 25
_CACHE: dict = {}


class Capture(Sink):
    """Keeps copies of what the logger sent, to compare with what the files hold."""

    def __init__(self):
        self.episodes, self.probes, self.rows = [], [], []

    def episode(self, clock, record):
        self.episodes.append((clock, copy.deepcopy(record)))

    def probe(self, clock, data):
        self.probes.append((clock, copy.deepcopy(data)))

    def scalars(self, clock, values):
        self.rows.append((clock, dict(values)))


def rendering_unavailable() -> str | None:
    from ira.rendering import RenderingUnavailableError
    from ira.sinks.render import ensure_backend

    try:
        ensure_backend()
    except RenderingUnavailableError as e:
        return str(e)
    return None


def run_config(render: bool):
    """The tiny run's config, every recording sink on (whatever the shared tiny defaults)."""
    return configlib.resolve(tiny_config("ira", **RUN, **{
        "logging.render.enabled": render, "logging.rerun.enabled": True,
        "logging.mcap.enabled": True, "logging.scene.enabled": True,
        "logging.probes.num": 4, "logging.render.every_evals": 2}))


def run_tiny(workdir: str, render: bool):
    """Trains the tiny run in-process with a Capture sink; returns (capture, trainer)."""
    from ira.loop import Trainer

    cfg = run_config(render)
    logger, hooks = sinks.build(cfg, workdir, seed=0)
    capture = Capture()
    logger.sinks.append(capture)
    trainer = Trainer(cfg, workdir, 0, "cpu", logger, hooks)
    trainer.run()
    trainer.close()
    logger.close()
    return capture, trainer


def tiny_run(tmp_path_factory):
    """The tiny run's workdir and capture, made once per test session (shared with
    test_replay_mcap.py)."""
    if "run" not in _CACHE:
        reason = rendering_unavailable()
        workdir = str(tmp_path_factory.mktemp("sinks") / "ira")
        os.makedirs(workdir)
        capture, _ = run_tiny(workdir, render=reason is None)
        _CACHE["run"] = (workdir, capture, reason)
    return _CACHE["run"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return tiny_run(tmp_path_factory)


# ---------------------------------------------------------------------- Rerun


def read_rrd(paths, static=False):
    """entity path -> temporal rows (static rows with static=True), and the recording ids,
    over segment files."""
    from rerun.chunk import RrdReader

    rows, ids, timelines = Counter(), set(), {}
    for path in paths:
        reader = RrdReader(path)
        assert reader.blueprints(), f"{path} has no default blueprint"
        ids.update(r.recording_id for r in reader.recordings())
        for chunk in reader.stream().to_chunks():
            if chunk.is_static == static:
                rows[chunk.entity_path] += chunk.num_rows
                timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    return rows, ids, timelines


def blueprint_rows(path):
    """The default blueprint of an .rrd: [(entity path, {component: value})]."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    out = []
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        d = chunk.to_record_batch().to_pydict()
        out.append((chunk.entity_path, {k: v[-1] for k, v in d.items() if ":" in k}))
    return out


def read_focus_half(path) -> float:
    """The half-size of the box world/focus spans (its two static points)."""
    from rerun.chunk import RrdReader

    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path == "/world/focus" and chunk.is_static:
            d = chunk.to_record_batch().to_pydict()
            if "Points3D:positions" in d:
                pts = np.array(d["Points3D:positions"][-1])
                return float(np.abs(pts).max())
    raise AssertionError(f"{path}: no world/focus points")


def clear_frames(paths, entity):
    """The frames at which `entity` was cleared, over segment files."""
    from rerun.chunk import RrdReader

    out = []
    for path in paths:
        for chunk in RrdReader(path).stream().to_chunks():
            if chunk.entity_path == entity and not chunk.is_static:
                d = chunk.to_record_batch().to_pydict()
                assert d["Clear:is_recursive"] == [[True]] * len(d["frame"])
                out += d["frame"]
    return sorted(out)


def scalar_values(paths, entity):
    """[(step, value)] of a scalar entity over segment files."""
    from rerun.chunk import RrdReader

    out = []
    for path in paths:
        for chunk in RrdReader(path).stream().to_chunks():
            if chunk.entity_path == entity and not chunk.is_static:
                d = chunk.to_record_batch().to_pydict()
                out += [(s, v[0]) for s, v in zip(d["step"], d["Scalars:scalars"])]
    return sorted(out)


def test_rerun_segments_read_back(run):
    workdir, capture, no_render = run
    segs = [p for _, p in segments(workdir)]
    # Segment 0 up to the first checkpoint, 1 up to the second: nothing after it.
    assert [os.path.basename(p) for p in segs] == ["recording-0000.rrd", "recording-0001.rrd"]
    verify = subprocess.run([os.path.join(os.path.dirname(sys.executable), "rerun"), "rrd",
                             "verify", *segs], capture_output=True, text=True,
                            env={**os.environ, "CI": "true"})
    assert verify.returncode == 0, verify.stderr
    rows, ids, timelines = read_rrd(segs)
    assert len(ids) == 1  # one recording across segments
    train_rows = sum(1 for _, v in capture.rows if "train/critic_loss" in v)
    for key in ("train/critic_loss", "train/td_loss", "train/rde_loss", "train/actor_loss",
                "train/gag_loss", "train/actor_q_loss", "train/mu", "train/q1", "train/q2",
                "train/target_q", "ira/distance_mean"):
        assert rows[f"/{key}"] == train_rows, key
    for key in ("eval/return", "eval/overestimation", "eval/q_mean", "eval/mc_return_mean"):
        assert rows[f"/{key}"] == 2, key
    assert timelines["/train/critic_loss"] >= {"step", "frame", "update"}
    assert rows["/train/episode_return"] == 200 // EPISODE
    ep = "/eval/episode_0"
    for name in ("reward", "discount", "mc_return", "q/q1", "q/q2", "q/min", "action/a0",
                 "obs", "neighbours/distance", "neighbours/target_q", "neighbours/opt"):
        assert rows[f"{ep}/{name}"] == 2 * EPISODE, name
    # The rendered evaluation's frames, and one placeholder at the unrendered one's start.
    assert rows[f"{ep}/camera"] == (0 if no_render else (EPISODE + 1) // 2 + 1)
    # The 3D scene: static geoms once per segment, a pose per moving body and step, and
    # world/focus (what the 3D view follows) at the cart's position.
    assert rows["/world/cart"] == 2 * EPISODE and rows["/world/pole_1"] == 2 * EPISODE
    assert rows["/world/focus"] == 2 * EPISODE
    static = read_rrd(segs, static=True)[0]
    assert static["/world/rail1"] >= 2 and static["/world/cart/cart"] >= 2
    assert "/world/floor" not in static  # 8 m: too large to frame (framing.STATIC_MAX_EXTENT)
    # A Clear one frame before each episode: no plot line joins two evaluations' episodes.
    assert rows[ep] == 2
    assert clear_frames(segs, ep) == [c.frame - 1 for c, _ in capture.episodes]
    # Probes at both evaluations (IRA retrieves once the buffer holds k actions).
    assert rows["/probes/p0/neighbours/distance"] == 2 and rows["/probes/p3/action/pi"] == 2
    # Values equal what the loop logged.
    logged = [(c.step, v["eval/overestimation"]) for c, v in capture.rows
              if "eval/overestimation" in v]
    assert scalar_values(segs, "/eval/overestimation") == logged


def test_blueprint_opens_on_the_whole_run(run):
    """What the viewer shows on open: every training plot over the whole timeline (not
    Rerun's cursor +- window), the evaluation plots over one episode's worth of frames
    around the cursor, the time cursor following the latest data, the 3D eye tracking the
    body from the distance its tracked box asks for, the probe log in a panel."""
    from ira.sinks import framing

    workdir, capture, _ = run
    rows = blueprint_rows(segments(workdir)[0][1])
    comps = {}
    for path, c in rows:
        comps.setdefault(path, {}).update(c)
    kind = {p: c["ViewBlueprint:class_identifier"][0] for p, c in comps.items()
            if "ViewBlueprint:class_identifier" in c}
    plots = [p for p, k in kind.items() if k == "TimeSeries"]
    names = {comps[p]["ViewBlueprint:display_name"][0] for p in plots}
    # IRA's Training tab (only the views it fills), Evaluation (3), one per probe (4).
    assert names >= {"Returns", "Critic loss = TD + RDE", "Actor loss = -Q + GAG", "Q means",
                     "Q - MC return (evaluation)", "mu and retrieval",
                     "GAG against the policy gradient",
                     "Critic: Q1's last hidden layer at (s, pi(s))"}
    assert not names & {"ALH: hypothesis model", "MBPO: rollouts",
                        "Policy: entropy and temperature"}
    assert len(plots) == 9 + 3 + 4
    episode_frames = EPISODE * capture.episodes[0][1].frames_per_step
    for p in plots:
        scoped = comps[p]["ViewBlueprint:display_name"][0] in {"Reward", "Q vs MC return",
                                                                "Action a0"}
        want = {"start": -episode_frames, "end": episode_frames} if scoped else \
            {"start": None, "end": None}
        assert comps[f"{p}/TimeAxis"]["TimeAxis:view_range"] == [want]
        legend = comps[f"{p}/PlotLegend"]  # in a corner the data leaves free, or hidden
        assert "PlotLegend:corner" in legend or legend["PlotLegend:visible"] == [False]
    assert comps["/time_panel"]["TimePanelBlueprint:play_state"] == [3]  # Following
    assert comps["/time_panel"]["TimePanelBlueprint:timeline"] == ["frame"]
    (view3d,) = [p for p, k in kind.items() if k == "3D"]
    eye = comps[f"{view3d}/EyeControls3D"]
    assert eye["EyeControls3D:tracking_entity"] == ["/world/focus"]
    target, position = (np.array(eye[f"EyeControls3D:{k}"][0]) for k in ("look_target",
                                                                         "position"))
    focus = read_focus_half(segments(workdir)[0][1])
    assert np.linalg.norm(position - target) == pytest.approx(framing.eye_distance(focus))
    logs = {comps[p]["ViewBlueprint:space_origin"][0] for p, k in kind.items() if k == "TextLog"}
    assert logs == {"/log", "/probes/log"}



def series_names(paths):
    """entity path -> the legend names of its series (its static SeriesLines)."""
    from rerun.chunk import RrdReader

    out = {}
    for path in paths:
        for chunk in RrdReader(path).stream().to_chunks():
            d = chunk.to_record_batch().to_pydict()
            if chunk.is_static and "SeriesLines:names" in d:
                out[chunk.entity_path] = d["SeriesLines:names"][-1]
    return out


def scalar_range(paths, entity):
    """(min, max) over every value a scalar entity holds in the segment files."""
    from rerun.chunk import RrdReader

    values = []
    for path in paths:
        for chunk in RrdReader(path).stream().to_chunks():
            if chunk.entity_path == entity and not chunk.is_static:
                d = chunk.to_record_batch().to_pydict()
                values += [v for row in d["Scalars:scalars"] for v in row]
    return min(values), max(values)


# The legend placement chosen per plot (rerun_sink.TRAINING / EVALUATION): the corner the
# plot's data leave free, None where the plot's one series needs no legend.
LEGEND_CORNERS = {
    "Returns": "LeftTop", "Q means": "LeftTop", "Q - MC return (evaluation)": "LeftTop",
    "Critic loss = TD + RDE": "LeftTop", "Actor loss = -Q + GAG": "LeftBottom",
    "Critic: Q1's last hidden layer at (s, pi(s))": "RightTop",
    "GAG against the policy gradient": "RightTop",
    "Cosine of GAG's pull and Q ascent (median)": None, "mu and retrieval": "LeftTop",
    "Reward": None, "Q vs MC return": "RightTop", "Action a0": None,
}


def test_legends_leave_the_data_free(run):
    """Rerun 0.41 draws a legend inside a corner of the data area (PlotLegend: corner,
    visible; nothing outside the plot), so each legend of IRA's default layout is placed
    where the data are not: the corner per plot (LEGEND_CORNERS); no legend for one series;
    short names; the episode-scoped plots' legends on the right, the half of their window
    past the time cursor, which follows the latest data (nothing lies past it); and the
    bounded quantities on an axis whose band above their bounds holds the legend, with
    every logged value inside the bounds."""
    from ira.sinks import rerun_sink

    workdir, _, _ = run
    segs = [p for _, p in segments(workdir)]
    comps = {}
    for path, c in blueprint_rows(segs[0]):
        comps.setdefault(path, {}).update(c)
    queries = {p.rsplit("/", 1)[0]: c["ViewContents:query"] for p, c in comps.items()
               if "ViewContents:query" in c}
    names = series_names(segs)
    plots = {c["ViewBlueprint:display_name"][0]: p for p, c in comps.items()
             if c.get("ViewBlueprint:class_identifier") == ["TimeSeries"]
             and not re.match(r"p\d+: ", c["ViewBlueprint:display_name"][0])}  # probes: none
    assert set(plots) == set(LEGEND_CORNERS)
    declared = {p.title(frozenset({"ira", "td3", "retrieval", "best_of_k", "rde"})): p
                for p in rerun_sink.TRAINING + rerun_sink.EVALUATION}
    corners = {1: "LeftTop", 2: "RightTop", 3: "LeftBottom", 4: "RightBottom"}  # Corner2D
    for title, view in plots.items():
        legend = comps[f"{view}/PlotLegend"]
        shown = [e for e in names if query_matches(queries[view], e)]
        labels = [n for e in shown for n in names[e]]
        assert shown, title
        if LEGEND_CORNERS[title] is None:
            assert legend["PlotLegend:visible"] == [False], title
            assert len(labels) == 1, (title, labels)  # the title names the one series
            continue
        assert legend["PlotLegend:visible"] == [True], title
        assert corners[legend["PlotLegend:corner"][0]] == LEGEND_CORNERS[title], title
        plot = declared.get(title)
        assert len(labels) > 1 or (plot is not None and (len(plot.series) > 1 or plot.extra)), \
            (title, labels)  # a legend only where a plot can hold several series
        if plot is not None:  # the names given (a glob's further series keep their own)
            for _, label in plot.series:
                assert len(label) <= rerun_sink.LABEL_MAX, (title, label)
        if title in ("Reward", "Q vs MC return") or title.startswith("Action"):
            assert LEGEND_CORNERS[title].startswith("Right")
    # The time cursor follows the latest data, and the scoped plots' windows reach one
    # episode past it: nothing is drawn right of the cursor, where their legends are.
    assert comps["/time_panel"]["TimePanelBlueprint:play_state"] == [3]
    # Bounded quantities: the y axis spans the bounds and, above them, the legend's rows.
    for title, view in plots.items():
        plot = declared.get(title)
        if plot is None or plot.bounds is None:
            continue
        lo, hi = plot.bounds
        bottom, top = comps[f"{view}/ScalarAxis"]["ScalarAxis:range"][0]
        assert bottom < lo and top > hi, title
        rows = 0 if plot.legend is None else len(plot.series)
        assert (top - hi) / (top - bottom) >= rows * rerun_sink.LEGEND_BAND - 1e-9, title
        for path, _ in plot.series:
            vmin, vmax = scalar_range(segs, f"/{path}")
            assert lo <= vmin and vmax <= hi, (title, path, vmin, vmax)
    # Only bounded quantities get a fixed axis: the others fit their data.
    fixed = {t for t, v in plots.items() if f"{v}/ScalarAxis" in comps}
    assert fixed == {t for t, p in declared.items() if p.bounds is not None and t in plots}


@pytest.mark.parametrize("action_dims", [1, 2, 6, 12, 21])
def test_q_plot_is_tall_enough_for_its_four_legend_rows(action_dims):
    """Rerun lists legend names one per row and cuts off the rows a view is too short for
    (the 4th of Q vs MC return's, issue 43): the Q plot takes at least a quarter of the
    Evaluation tab's right column and at least 4/3 of the share (1.5) an action plot whose
    legend has LEGEND_MAX rows gets, with any number of action plots."""
    from ira.sinks.rerun_sink import EVALUATION, LEGEND_MAX, Layout, View, blueprint

    q = next(p for p in EVALUATION if p.name == "Q vs MC return")
    assert len(q.series) == 4 > LEGEND_MAX
    tab = next(c for c in blueprint(Layout(), view=View(action_dims=action_dims)
                                    ).root_container.contents if c.name == "Evaluation")
    column = tab.contents[1]
    shares = dict(zip([v.name for v in column.contents], column.row_shares))
    assert shares["Q vs MC return"] / sum(shares.values()) >= 0.25 - 1e-9
    assert shares["Q vs MC return"] >= 4 / 3 * 1.5 - 1e-9


def default_views(path):
    """The plots of an .rrd's default blueprint: [(title, queries with $origin resolved)]
    for its time-series and bar-chart views."""
    views, queries = {}, {}
    for entity, c in blueprint_rows(path):
        if c.get("ViewBlueprint:class_identifier", [None])[0] in ("TimeSeries", "BarChart"):
            views[entity] = (c["ViewBlueprint:display_name"][0],
                             c["ViewBlueprint:space_origin"][0])
        if "ViewContents:query" in c:
            queries[entity.rsplit("/", 1)[0]] = c["ViewContents:query"]
    return [(name, [q.replace("$origin", origin.rstrip("/")) for q in queries[v]])
            for v, (name, origin) in views.items()]


def query_matches(queries, entity) -> bool:
    """Whether a view with these entity-path queries ("/a", "/a/**", "- /a") shows entity."""
    def hit(q):
        return entity == q or (q.endswith("/**") and (entity + "/").startswith(q[:-2]))
    return (any(hit(q) for q in queries if not q.startswith("- "))
            and not any(hit(q[2:]) for q in queries if q.startswith("- ")))


# Logged but no curve by design: counters, settings and MBPO's elite indices.
UNPLOTTED = {"/train/episode", "/train/epochs", "/train/lr", "/train/return_scale"}
UNPLOTTED_PREFIXES = ("/mbpo/elite_",)
ALGORITHM_RUNS = {
    "ira": {}, "td3": {}, "ddpg": {}, "nntd3": {}, "peer": {}, "sac": {},
    "alh": ALH_SMALL, "mbpo": MBPO_SMALL,
    "ppo": {"ppo.rollout_steps": 64, "ppo.minibatches": 2, "ppo.epochs": 1},
}


@pytest.mark.parametrize("algorithm", sorted(ALGORITHM_RUNS))
def test_every_view_of_the_default_layout_has_data_and_every_curve_a_view(algorithm,
                                                                           tmp_path):
    """What a user sees on opening a run of each algorithm: no empty plot (a view for
    metrics another algorithm logs), and each training metric the run logs in some plot."""
    from ira.loop import trainer_class

    cfg = configlib.resolve(tiny_config(algorithm, num_steps=200, **{
        "logging.rerun.enabled": True, "logging.mcap.enabled": False,
        "logging.probes.num": 2, **ALGORITHM_RUNS[algorithm]}))
    workdir = str(tmp_path)
    logger, hooks = sinks.build(cfg, workdir, seed=0)
    trainer = trainer_class(cfg)(cfg, workdir, 0, "cpu", logger, hooks)
    trainer.run()
    trainer.close()
    logger.close()
    segs = [p for _, p in segments(workdir)]
    entities = set(read_rrd(segs)[0])
    views = default_views(segs[0])
    empty = [name for name, q in views if not any(query_matches(q, e) for e in entities)]
    assert not empty, f"{algorithm}: views without data: {empty}"
    unshown = {e for e in entities if e.startswith(("/train/", "/ira/", "/alh/", "/mbpo/"))
               and not any(query_matches(q, e) for _, q in views)
               and not e.startswith(UNPLOTTED_PREFIXES)} - UNPLOTTED
    assert not unshown, f"{algorithm}: logged but in no view: {sorted(unshown)}"
    logs = {c["ViewBlueprint:space_origin"][0] for _, c in blueprint_rows(segs[0])
            if c.get("ViewBlueprint:class_identifier") == ["TextLog"]}
    if algorithm in ("ira", "nntd3"):  # the retrieval probes, with the neighbours
        assert any(name == "p0: neighbour distances" for name, _ in views)
        assert logs == {"/log", "/probes/log"} and "/probes/log" in entities
    elif algorithm != "ppo":  # pi and Q at the probe states
        assert any(name == "p1: Q(s, pi(s)) per critic" for name, _ in views)
    else:  # PPO keeps no replay buffer to draw probe states from
        assert not any(name.startswith("p0:") for name, _ in views)
    if algorithm not in ("ira", "nntd3"):  # no neighbours, so no probe log
        assert logs == {"/log"} and "/probes/log" not in entities
    assert_series_only_where_defined(cfg, entities)
    # PPO's one value head is V(s), not a Q: so named in the Evaluation tab's Q plot.
    q_names = series_names(segs)["/eval/episode_0/q/q1"]
    titles = {name for name, _ in views}
    if algorithm == "ppo":
        assert q_names == ["V"] and "V vs MC return" in titles
    else:
        assert q_names == ["Q1"] and "Q vs MC return" in titles


def assert_series_only_where_defined(cfg, entities: set[str]) -> None:
    """The evaluation episode's per-step series and the probes hold only quantities the
    run defines: one Q per critic (PPO: V alone), their minimum only over two or more;
    neighbours only for the retrieving algorithms, their target-Q ranking (target_q, opt,
    sub, a_sub) only for IRA's best-of-k anchor with k > 1 (NN-TD3 takes the one nearest)."""
    ep = "/eval/episode_0"
    critics = 1 if cfg.algorithm == "ppo" else int(cfg.agent.num_critics)
    want_q = {f"{ep}/q/q{i + 1}" for i in range(critics)} | (
        {f"{ep}/q/min"} if critics > 1 else set())
    assert {e for e in entities if e.startswith(f"{ep}/q/")} == want_q, cfg.algorithm
    retrieves = cfg.algorithm in ("ira", "nntd3")
    ranked = configlib.spec_of(cfg).anchor == "best_of_k" and cfg.ira.k > 1
    neighbours = {e.rsplit("/", 1)[1] for e in entities if e.startswith(f"{ep}/neighbours/")}
    assert neighbours == ({"distance"} | ({"target_q", "opt", "sub"} if ranked else set())
                          if retrieves else set()), cfg.algorithm
    probe = {e.split("/", 3)[3] for e in entities if e.startswith("/probes/p0/")}
    if cfg.algorithm != "ppo":
        assert probe == {"action/pi", "q_pi"} | (
            {"neighbours/distance", "action/a_opt"} if retrieves else set()) | (
            {"neighbours/target_q", "neighbours/opt", "neighbours/sub", "action/a_sub"}
            if ranked else set()), cfg.algorithm


def test_series_have_distinct_colours_and_names_per_plot(run):
    from rerun.chunk import RrdReader

    from ira.sinks import rerun_sink

    workdir, _, _ = run
    styles = {}
    for _, path in segments(workdir):
        for chunk in RrdReader(path).stream().to_chunks():
            d = chunk.to_record_batch().to_pydict()
            if chunk.is_static and "SeriesLines:colors" in d:
                styles[chunk.entity_path] = (tuple(d["SeriesLines:colors"][0]),
                                             d["SeriesLines:names"][0])
    for plot in rerun_sink.TRAINING + rerun_sink.EVALUATION:
        present = [(f"/{p}", label) for p, label in plot.series if f"/{p}" in styles]
        assert present or not plot.series or (plot.only and "ira" not in plot.only), plot.name
        colours = [styles[p][0] for p, _ in present]
        assert len(set(colours)) == len(colours), plot.name
        assert [styles[p][1] for p, _ in present] == [[label] for _, label in present]
    # Per-dimension series (actions of a 3-D task) get one colour per dimension.
    colours, names = rerun_sink.series_styles({"eval/episode_0/action": 3})[
        "eval/episode_0/action"]
    assert names == ["action[0]", "action[1]", "action[2]"]
    assert len({tuple(c) for c in colours}) == 3



def log_lines(path):
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path == "/log":
            out += [t[0] for t in chunk.to_record_batch().to_pydict()["TextLog:text"]]
    return out


@pytest.mark.parametrize("after", ["text", "rows"])
def test_every_segment_holds_the_layout_once(tmp_path, after):
    """Each segment holds the layout once, also one that holds only the log lines after the
    last checkpoint (main's "done" line): Rerun 0.41's viewer, given a run's segments
    together, opens with its own heuristic layout when the last one has none
    (`bench/archive/recordings/`, issue 43)."""
    from rerun.chunk import RrdReader

    from ira.logger import Clock
    from ira.sinks import rerun_sink

    sink = rerun_sink.RerunSink(str(tmp_path), "t", 80, rerun_sink.Layout(num_probes=2))
    sink.view = rerun_sink.View(episode_frames=10, action_dims=2)
    sink.text(Clock(0, 0, 0), "training ...")
    sink.scalars(Clock(1, 2, 1), {"train/critic_loss": 1.0, "eval/return": 3.0})
    sink.position()  # the last checkpoint
    if after == "rows":
        sink.scalars(Clock(2, 4, 2), {"train/critic_loss": 0.5})
    sink.text(Clock(2, 4, 2), "done: score 3.0")
    sink.close()
    (_, first), (_, last) = segments(str(tmp_path))
    assert "training ..." in log_lines(first) and log_lines(last) == ["done: score 3.0"]
    for path in (first, last):
        assert len(RrdReader(path).blueprints()) == 1, path
    # tools/rrd_sizes.py counts one layout per file, most of the lone line's segment
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    try:
        import rrd_sizes
    finally:
        sys.path.pop(0)
    sizes = [rrd_sizes.sizes(p, str(tmp_path)) for p in (first, last)]
    assert [s["blueprints"] for s in sizes] == [1, 1]
    assert sizes[0]["blueprint_chunks"] == sizes[1]["blueprint_chunks"] > 10
    assert 0.5 * sizes[1]["bytes"] < sizes[1]["blueprint_bytes"] < sizes[1]["bytes"]


_DISK_FULL = r"""
import errno, sys
from ira.logger import Clock
from ira.sinks import rerun_sink
rerun_sink.FLUSH_TIMEOUT_S = 10.0
sink = rerun_sink.RerunSink(sys.argv[1], "t", 80, rerun_sink.Layout())
try:
    for i in range(100):  # ~20 KB a round: the 128 KiB fill within 10 rounds
        sink.scalars(Clock(i, i, i), {f"train/k{j}": float(i) for j in range(200)})
        sink.flush()
except OSError as e:
    assert e.errno == errno.ENOSPC and sys.argv[1] in str(e), e
    sink.close()  # the writer is gone: closing does not raise again
    print("ENOSPC")
"""


def test_rerun_disk_full_is_enospc(tmp_path):
    """A full disk under the Rerun writer is OSError(ENOSPC), which main turns into its
    one-line message and exit 4 (a tiny tmpfs; skipped where mounting is not allowed). In
    its own process, with a deadline: Rerun's writer can leave a flush unanswered when it
    dies (rerun_sink.FLUSH_TIMEOUT_S), and no such wait may stall the suite."""
    mount = tmp_path / "full"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=128k", "tmpfs", str(mount)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        p = subprocess.run([sys.executable, "-c", _DISK_FULL, str(mount)], cwd=ROOT,
                           capture_output=True, text=True, timeout=90)
        assert p.returncode == 0 and p.stdout.strip() == "ENOSPC", p.stderr[-2000:]
    finally:
        subprocess.run(["umount", str(mount)], check=True)


def test_unwritable_mcap_dir_fails_at_start_up(tmp_path):
    """mcap/ that cannot be written (here a file in its place; a read-only directory acts
    the same for non-root users) is a one-line ConfigError when the sink opens."""
    from ira.sinks.mcap_sink import McapSink, UnwritableDirError

    (tmp_path / "mcap").write_text("not a directory")
    with pytest.raises(UnwritableDirError, match="cannot write MCAP episodes to .*mcap "
                       ".*--config.logging.mcap.enabled=False") as e:
        McapSink(str(tmp_path), 4096, "zstd", 80, None, {})
    assert "\n" not in str(e.value) and isinstance(e.value, ConfigError)


def test_read_only_mcap_dir_fails_at_start_up(tmp_path):
    """A read-only mcap/ (a read-only bind mount, since root ignores permission bits; chmod
    for other users) is the same one-line error when the sink opens, before any training;
    `ira.main` prints ConfigErrors as `error: ...` with exit status 2."""
    from ira.sinks.mcap_sink import McapSink, UnwritableDirError

    mcap = tmp_path / "mcap"
    mcap.mkdir()
    mounted = subprocess.run(["mount", "--bind", "-o", "ro", str(mcap), str(mcap)],
                             capture_output=True).returncode == 0
    if not mounted and os.geteuid() == 0:
        pytest.skip("cannot make a read-only bind mount here")
    if not mounted:
        os.chmod(mcap, 0o555)
    try:
        with pytest.raises(UnwritableDirError, match="Read-only file system|Permission"):
            McapSink(str(tmp_path), 4096, "zstd", 80, None, {})
    finally:
        if mounted:
            subprocess.run(["umount", str(mcap)], check=True)


def test_probes_are_fixed_states_with_ranked_neighbours(run):
    _, capture, _ = run
    (_, first), (_, second) = capture.probes
    np.testing.assert_array_equal(first["obs"], second["obs"])  # chosen once per run
    assert first["obs"].shape == (4, 5) and first["pi"].shape == (4, 1)
    k = 4
    assert first["distances"].shape == (4, k) and first["target_q"].shape == (4, k)
    assert np.all(np.diff(first["distances"], axis=1) >= 0)  # nearest first
    rows = np.arange(4)
    assert np.all(first["target_q"][rows, first["opt"]] >= first["target_q"][rows, first["sub"]])
    np.testing.assert_array_equal(first["a_opt"], first["neighbours"][rows, first["opt"]])


# ---------------------------------------------------------------------- MCAP


def test_mcap_episode_files_read_back(run):
    workdir, capture, no_render = run
    files = mcap_sink.episode_files(os.path.join(workdir, "mcap"))
    assert [os.path.basename(f) for f in files] == ["eval-000000100-00.mcap",
                                                    "eval-000000200-00.mcap"]
    for path, (clock, rec) in zip(files, capture.episodes):
        ep = mcap_sink.read_file(path)
        assert ep.truncated is None and ep.chunks >= 1
        counts = {t: len(m) for t, m in ep.messages.items()}
        for topic in mcap_sink.STEP_TOPICS:
            assert counts[topic] == rec.length == EPISODE, topic
        assert set(ep.encodings.values()) == {"protobuf"}
        assert ep.schemas["/obs"] == "ira.Observation"
        assert ep.schemas["/tf"] == "foxglove.FrameTransforms"
        assert ep.schemas["/scene"] == "foxglove.SceneUpdate" and counts["/scene"] == 1
        rendered = clock.step == 100 and not no_render
        assert counts.get("/camera", 0) == (13 if rendered else 0)
        if rendered:
            assert ep.schemas["/camera"] == "foxglove.CompressedImage"
            _, t, img = ep.messages["/camera"][1]
            assert t == 2 and img["format"] == "jpeg" and img["timestamp_ns"] == 40_000_000
            assert img["data"][:2] == b"\xff\xd8"  # a JPEG
        # Decoded values equal the logged float32 arrays; times are simulator time.
        msgs = {t: [m for _, _, m in ep.messages[t]] for t in ep.messages}
        np.testing.assert_array_equal(np.float32([m["obs"] for m in msgs["/obs"]]), rec.obs)
        np.testing.assert_array_equal(np.float32([m["action"] for m in msgs["/action"]]),
                                      rec.action)
        np.testing.assert_array_equal(np.float32([m["reward"] for m in msgs["/reward"]]),
                                      rec.reward)
        np.testing.assert_array_equal(np.float32([m["q"] for m in msgs["/q"]]), rec.q)
        np.testing.assert_array_equal(np.float32([m["min_q"] for m in msgs["/q"]]),
                                      rec.q.min(axis=1))
        np.testing.assert_array_equal(np.float32([m["actions"] for m in msgs["/neighbours"]]),
                                      rec.neighbours)
        np.testing.assert_array_equal(np.float32([m["target_q"] for m in msgs["/neighbours"]]),
                                      rec.neighbour_q)
        # a_opt / a_sub as the learner ranked them (EpisodeRecord), not re-ranked by the sink
        assert [m["opt"] for m in msgs["/neighbours"]] == rec.neighbour_opt.tolist()
        assert [m["sub"] for m in msgs["/neighbours"]] == rec.neighbour_sub.tolist()
        top = np.argmax(rec.neighbour_q, axis=1)  # the best target-Q (no ties in float data)
        np.testing.assert_array_equal(rec.neighbour_opt, top)
        assert [t for t, _, _ in ep.messages["/obs"]] == [t * 20_000_000 for t in range(25)]
        # The 3D scene: world -> cart and pole_1 at every step, at the recorded poses.
        tf = msgs["/tf"][7].transforms
        assert [(x.parent_frame_id, x.child_frame_id) for x in tf] == [
            ("world", "cart"), ("world", "pole_1")]
        np.testing.assert_allclose([tf[1].translation.x, tf[1].translation.y,
                                    tf[1].translation.z], rec.body_pos[7, 2], rtol=1e-6)
        np.testing.assert_allclose([tf[1].rotation.w, tf[1].rotation.x], rec.body_quat[7, 2, :2],
                                   rtol=1e-6)
        update = msgs["/scene"][0]
        assert {e.id for e in update.entities} == {"world", "cart", "pole_1"}
        assert all(e.frame_locked and e.frame_id == e.id for e in update.entities)
        assert ep.episode["step"] == str(clock.step) and ep.episode["length"] == "25"
        assert ep.episode["focus"] == "cart" and ep.episode["encoding"] == "protobuf"
        assert json.loads(ep.run["config"])["algorithm"] == "ira"
        assert ep.run["seed"] == "0" and ep.run["commit"] and \
            "mcap" in json.loads(ep.run["packages"])
        assert not any("." in k for m in msgs.values() for msg in m if isinstance(msg, dict)
                       for k in msg)
        assert not any("." in t for t in ep.messages)


def test_mcap_read_by_rerun_own_loader(run):
    """Rerun's MCAP loader (the one the viewer uses) decodes every channel: the camera into
    images, the transforms into Transform3Ds with the body frames, the ira.* messages by
    protobuf reflection."""
    from rerun.chunk import McapReader

    workdir, capture, no_render = run
    path = mcap_sink.episode_files(os.path.join(workdir, "mcap"))[0]
    rows, columns = Counter(), {}
    for chunk in McapReader(path).stream().to_chunks():
        if chunk.is_static:
            continue
        rows[chunk.entity_path] += chunk.num_rows
        for k, v in chunk.to_record_batch().to_pydict().items():
            columns.setdefault(chunk.entity_path, {}).setdefault(k, []).extend(v)
    assert rows["/tf"] == 2 * EPISODE  # a row per transform: world -> cart, -> pole_1
    frames = columns["/tf"]
    assert {f for row in frames["Transform3D:child_frame"] for f in row} == {"cart", "pole_1"}
    assert {f for row in frames["Transform3D:parent_frame"] for f in row} == {"world"}
    for topic in ("/obs", "/action", "/reward", "/q", "/neighbours"):
        assert rows[topic] == EPISODE, topic
        assert not any(k.startswith("McapMessage") for k in columns[topic]), topic
    if not no_render:
        assert rows["/camera"] == 13 and "EncodedImage:blob" in columns["/camera"]


# ---------------------------------------------------------------------- resume


def test_resume_from_checkpoint_continues_without_duplicates(run, tmp_path):
    """Resume the tiny run from its first checkpoint, as after a crash past it."""
    from ira.loop import Trainer

    source, _, no_render = run
    workdir = str(tmp_path / "resumed")
    shutil.copytree(source, workdir)
    state = torch.load(os.path.join(workdir, "checkpoint.prev.pt"), weights_only=True)
    assert state["run"]["step"] == 100
    before = read_rrd([p for _, p in segments(workdir)])[1]
    cfg = run_config(render=no_render is None)
    logger, hooks = sinks.build(cfg, workdir, seed=0, start_step=100)
    trainer = Trainer(cfg, workdir, 0, "cpu", logger, hooks)
    trainer.load_checkpoint(state)
    assert hooks.probe_obs is not None  # the probes survive the resume
    trainer.run()
    trainer.close()
    logger.close()
    segs = [p for _, p in segments(workdir)]
    assert len(segs) == 2  # the segment after the checkpoint was replaced, not duplicated
    rows, ids, _ = read_rrd(segs)
    assert ids == before
    assert rows["/eval/return"] == 2 and rows["/eval/episode_0/reward"] == 2 * EPISODE
    assert [s for s, _ in scalar_values(segs, "/eval/return")] == [100, 200]
    files = mcap_sink.episode_files(os.path.join(workdir, "mcap"))
    assert [os.path.basename(f) for f in files] == ["eval-000000100-00.mcap",
                                                    "eval-000000200-00.mcap"]


def test_truncate_drops_only_what_follows_the_position(tmp_path):
    """Sink contract with synthetic data: position() marks, truncate() cuts back to it."""
    from ira.sinks.mcap_sink import McapSink
    from ira.sinks.rerun_sink import Layout, RerunSink

    context = type("Ctx", (), {"control_timestep": 0.01, "scene": None})()
    rec = fake_record(10)
    r = RerunSink(str(tmp_path), "t", 80, Layout(), scene_source=context)
    m = McapSink(str(tmp_path), 4096, "zstd", 80, context, {"seed": "0"})
    for sink in (r, m):
        sink.scalars(Clock(10, 20, 5), {"train/x": 1.0})
        sink.episode(Clock(10, 20, 5), rec)
    pos = {"r": r.position(), "m": m.position()}
    for sink in (r, m):
        sink.episode(Clock(20, 40, 15), rec)
        sink.flush()  # a crash now: segment 1 and eval-20 exist but follow the checkpoint
    r2 = RerunSink(str(tmp_path), "t", 80, Layout(), scene_source=context)
    m2 = McapSink(str(tmp_path), 4096, "zstd", 80, context, {"seed": "0"})
    r2.truncate(pos["r"])
    m2.truncate(pos["m"])
    assert [i for i, _ in segments(str(tmp_path))] == [0]
    assert [os.path.basename(f) for f in mcap_sink.episode_files(str(tmp_path / "mcap"))] \
        == ["eval-000000010-00.mcap"]
    for sink in (r2, m2):
        sink.episode(Clock(20, 40, 15), rec)
        sink.close()
    rows, ids, _ = read_rrd([p for _, p in segments(str(tmp_path))])
    assert ids == {r.recording_id} and rows["/eval/episode_0/reward"] == 20
    assert rows["/train/x"] == 1


def test_mcap_min_q_only_over_two_or_more_critics(tmp_path, monkeypatch):
    """One critic (DDPG's Q, PPO's V) has no minimum over critics: its /q messages have no
    min_q (a proto3 field with presence: absent, not 0); two critics have it. A file
    written before, with min_q a plain field set always, still reads with it."""
    from ira.sinks.mcap_sink import McapSink

    context = type("Ctx", (), {"control_timestep": 0.01, "scene": None})()
    one = fake_record(6)
    one.q = one.q[:, :1].copy()
    two = fake_record(6)
    McapSink(str(tmp_path), 4096, "zstd", 80, context, {}).episode(Clock(10, 20, 5), one)
    McapSink(str(tmp_path), 4096, "zstd", 80, context, {}).episode(Clock(20, 40, 9), two)
    monkeypatch.setattr(mcap_sink, "_PRESENCE", set())  # the schema of the files before
    monkeypatch.setattr(mcap_sink, "_CACHE", {})
    McapSink(str(tmp_path), 4096, "zstd", 80, context, {}).episode(Clock(30, 60, 13), two)
    monkeypatch.undo()
    old_two, new_one, new_two = (tmp_path / "mcap" / mcap_sink.file_name(s, 0)
                                 for s in (30, 10, 20))
    q = {}
    for name, path in (("new_one", new_one), ("new_two", new_two), ("old_two", old_two)):
        q[name] = [m for _, _, m in mcap_sink.read_file(str(path)).messages["/q"]]
    assert all("min_q" not in m for m in q["new_one"])
    np.testing.assert_array_equal(np.float32([m["q"] for m in q["new_one"]]), one.q)
    np.testing.assert_array_equal(np.float32([m["min_q"] for m in q["new_two"]]),
                                  two.q.min(axis=1))
    for name, rec in (("new_one", one), ("new_two", two), ("old_two", two)):
        np.testing.assert_array_equal(
            np.float32([mcap_sink.predicted_q(m) for m in q[name]]), rec.q.min(axis=1))


def fake_record(T: int, obs_dim: int = 3, act_dim: int = 2) -> EpisodeRecord:
    rng = np.random.default_rng(0)
    return EpisodeRecord(
        index=0, obs=rng.normal(size=(T, obs_dim)).astype(np.float32),
        action=rng.uniform(-1, 1, (T, act_dim)).astype(np.float32),
        reward=rng.uniform(size=T).astype(np.float32), discount=np.ones(T, np.float32),
        q=rng.normal(size=(T, 2)).astype(np.float32), mc_return=np.zeros(T, np.float32),
        frames_per_step=2)


# ---------------------------------------------------------------------- scene

_MJCF = """
<mujoco>
  <asset><mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1"/>
    <body name="torso" pos="0 0 1" quat="0.7071068 0 0.7071068 0">
      <freejoint/>
      <geom name="box" type="box" size="0.1 0.2 0.3" rgba="1 0 0 1"/>
      <geom name="ball" type="sphere" size="0.05" pos="0.3 0 0"/>
      <geom name="limb" type="capsule" size="0.02 0.15" pos="0 0.3 0"/>
      <geom name="can" type="cylinder" size="0.03 0.1"/>
      <geom name="egg" type="ellipsoid" size="0.1 0.05 0.02"/>
      <geom name="tet" type="mesh" mesh="tet"/>
      <geom name="hidden" type="box" size="1 1 1" group="3"/>
      <body name="empty" pos="1 0 0"><joint type="hinge"/><geom type="sphere" size="0.1"
        rgba="0 0 0 0"/></body>
    </body>
  </worldbody>
</mujoco>
"""


def test_scene_from_model_and_quaternion_order(tmp_path):
    import mujoco
    import rerun as rr

    model = mujoco.MjModel.from_xml_string(_MJCF)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    s = scene.Scene.from_model(model)
    kinds = {g.name: g.kind for g in s.geoms}
    assert kinds == {"floor": scene.PLANE, "box": scene.BOX, "ball": scene.SPHERE,
                     "limb": scene.CAPSULE, "can": scene.CYLINDER, "egg": scene.ELLIPSOID,
                     "tet": scene.MESH}  # the group-3 and transparent geoms are not drawn
    tet = next(g for g in s.geoms if g.kind == scene.MESH)
    assert tet.vertices.shape == (4, 3) and tet.faces.shape == (4, 3)
    assert s.moving.tolist() == [1]  # torso; the world body never moves
    # MuJoCo wxyz -> Rerun xyzw.
    np.testing.assert_allclose(scene.xyzw(data.xquat[1]), [0, 0.7071068, 0, 0.7071068],
                               atol=1e-6)
    rec = rr.RecordingStream("scene_test", recording_id="s")
    path = str(tmp_path / "scene.rrd")
    rec.save(path)
    s.log_static(rec)
    T = 3
    s.log_poses(rec, [rr.TimeColumn("frame", sequence=np.arange(T))],
                np.repeat(data.xpos[None], T, 0), np.repeat(data.xquat[None], T, 0))
    rec.flush()
    rec.disconnect()
    rows, _, _ = read_rrd_no_blueprint(path)
    assert rows["/world/torso"] == T and rows["/world/torso/tet"] == 2  # transform + mesh
    assert rows["/world/floor"] == 2 and "/world/torso/hidden" not in rows
    assert rows["/world/focus"] == T + 1  # the torso position per step, and its marker
    # The primitives both viewers draw: a capsule is a cylinder and two end spheres, a plane
    # a thin box to scale; they survive the trip through a foxglove.SceneUpdate.
    prims = {p.name: p for p in s.primitives()}
    assert prims["limb"].kind == scene.CYLINDER_P and prims["limb_a"].kind == scene.SPHERE_P
    np.testing.assert_allclose(prims["limb"].size, [0.04, 0.04, 0.3], rtol=1e-6)
    np.testing.assert_allclose(prims["limb_b"].pos - prims["limb"].pos, [0, 0, 0.15],
                               atol=1e-6)
    assert prims["floor"].kind == scene.BOX_P and prims["floor"].size[0] == 20.0
    np.testing.assert_allclose(prims["box"].size, [0.2, 0.4, 0.6], rtol=1e-6)
    back = {p.name: p for p in scene.primitives_from_scene_update(s.scene_update())}
    assert back.keys() == prims.keys()
    for name, p in prims.items():
        q = back[name]
        assert (q.body, q.kind) == (p.body, p.kind), name
        for field in ("pos", "quat", "size", "rgba"):
            np.testing.assert_allclose(getattr(q, field), getattr(p, field), atol=1e-6)
    np.testing.assert_array_equal(back["tet"].faces, prims["tet"].faces)


def test_textured_floor_takes_its_texture_colour():
    """The suite's floors are a white material with a checker texture: drawn white they
    vanish on a light background, so they take the texture's mean colour."""
    import mujoco

    model = mujoco.MjModel.from_xml_string("""
<mujoco><asset>
  <texture name="grid" type="2d" builtin="checker" rgb1=".1 .2 .3" rgb2=".3 .4 .5"
           width="8" height="8"/>
  <material name="grid" texture="grid" texrepeat="1 1"/>
</asset><worldbody><geom name="floor" type="plane" size="1 1 .1" material="grid"/>
  <body><freejoint/><geom type="sphere" size=".1"/></body></worldbody></mujoco>""")
    s = scene.Scene.from_model(model)
    floor = next(g for g in s.geoms if g.name == "floor")
    np.testing.assert_allclose(floor.rgba, [0.2, 0.3, 0.4, 1.0], atol=0.01)


def read_rrd_no_blueprint(path):
    from rerun.chunk import RrdReader

    rows = Counter()
    for chunk in RrdReader(path).stream().to_chunks():
        rows[chunk.entity_path] += chunk.num_rows
    return rows, None, None


# ---------------------------------------------------------------------- config


@pytest.mark.parametrize("path,value,match", [
    ("logging.render.height", 1000, "off-screen buffer"),
    ("logging.render.stride", 0, "logging.render.stride must be an integer >= 1"),
    ("logging.render.camera", -2, "logging.render.camera"),
    ("logging.render.jpeg_quality", 101, "jpeg_quality"),
    ("logging.mcap.compression", "gzip", "zstd, lz4, none"),
    ("logging.probes.num", -1, "logging.probes.num"),
])
def test_bad_logging_values_get_one_line_errors(path, value, match):
    cfg = tiny_config("ira", **{path: value})
    with pytest.raises(ConfigError, match=match) as e:
        settings.read(cfg)
    assert "\n" not in str(e.value)


def test_camera_out_of_range_is_a_config_error():
    from ira.envs import DMCEnv
    from ira.sinks.render import FrameSchedule

    s = settings.read(tiny_config("ira", **{"logging.render.camera": 7}))
    env = DMCEnv("cartpole", "balance", 0, 2)
    try:
        with pytest.raises(ConfigError, match="cartpole has 2 camera"):
            FrameSchedule(s.render).render_fn(25)(env, 0)
    finally:
        env.close()


def test_sinks_off_write_nothing_and_skip_the_work(tmp_path):
    from types import SimpleNamespace

    cfg = configlib.resolve(tiny_config("ira", **{"logging.rerun.enabled": False,
                                                  "logging.mcap.enabled": False}))
    logger, hooks = sinks.build(cfg, str(tmp_path), seed=0)
    trainer = SimpleNamespace(state=SimpleNamespace(evals=[]))
    assert hooks.render_fn(trainer) is None and hooks.bodies_fn(trainer) is None
    assert not hooks.wants_probes
    assert [type(s).__name__ for s in logger.sinks] == ["ConsoleSink", "JsonlSink"]
    logger.close()
    assert not glob.glob(str(tmp_path / "recording-*")) and not (tmp_path / "mcap").exists()


def test_render_cadence():
    from ira.sinks.render import FrameSchedule

    s = settings.read(tiny_config("ira", **{"logging.render.stride": 3,
                                            "logging.render.max_frames": 4,
                                            "logging.render.every_evals": 2}))
    sched = FrameSchedule(s.render)
    assert sched.steps(12) == [0, 3, 6, 9]  # stride 3 fits 4 frames into 12 steps
    assert sched.steps(30) == [0, 8, 16, 24]  # 4 frames spread over 30 steps: stride 8
    assert [t for t in range(30) if sched.step_due(t, None)] == [0, 3, 6, 9]  # no limit
    assert [e for e in range(5) if sched.evaluation_due(e)] == [0, 2, 4]


def test_frames_cover_the_whole_episode():
    """The default schedule on cheetah's 500-step episodes: at most 60 frames from step 0
    to the end, so no step's newest frame is more than a stride old."""
    from ira.envs import DMCEnv
    from ira.sinks.hooks import episode_steps
    from ira.sinks.render import FrameSchedule

    s = settings.read(configlib.resolve(tiny_config("ira", **{
        "logging.render.stride": 2, "logging.render.max_frames": 60})))
    steps = FrameSchedule(s.render).steps(500)
    assert len(steps) <= 60 and steps[0] == 0 and 500 - steps[-1] <= 9
    assert set(np.diff(steps)) == {9}
    env = DMCEnv("cartpole", "balance", 0, action_repeat=2, time_limit=0.5)
    try:
        assert episode_steps(env) == 25  # 50 frames of 0.01 s at action repeat 2
    finally:
        env.close()


def test_rendering_and_poses_leave_the_episode_unchanged():
    """Recording must not change what it records: the same episode with and without."""
    from ira.envs import DMCEnv
    from ira.sinks.render import FrameSchedule

    s = settings.read(tiny_config("ira"))
    if rendering_unavailable():
        pytest.skip(f"rendering is unavailable here: {rendering_unavailable()}")
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 1)).astype(np.float32)
    runs = []
    for record in (True, False):
        env = DMCEnv("cartpole", "balance", 3, 2)
        render = FrameSchedule(s.render).render_fn(None)
        obs = [env.reset()]
        for t, a in enumerate(actions):
            if record:
                assert render(env, t) is not None or t % 2
                env.physics.data.xpos.copy()
            obs.append(env.step(a).obs)
        env.close()
        runs.append(np.array(obs))
    np.testing.assert_array_equal(runs[0], runs[1])


def blueprint_copies(path) -> int:
    """How many copies of the layout an .rrd holds (3D views over its blueprint stores)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    n = 0
    for store in reader.blueprints():
        for chunk in reader.stream(store=store).to_chunks():
            d = chunk.to_record_batch().to_pydict()
            n += sum(1 for v in d.get("ViewBlueprint:class_identifier", []) if v == ["3D"])
    return n


def test_one_layout_per_segment_and_the_logs_hold_the_console_lines(run):
    workdir, capture, _ = run
    from rerun.chunk import RrdReader

    segs = [p for _, p in segments(workdir)]
    assert [blueprint_copies(p) for p in segs] == [1] * len(segs)
    lines, probe_rows = [], 0
    for path in segs:
        for chunk in RrdReader(path).stream().to_chunks():
            d = chunk.to_record_batch().to_pydict()
            if chunk.entity_path == "/log":
                lines += [t[0] for t in d["TextLog:text"]]
            elif chunk.entity_path == "/probes/log":
                probe_rows += len(d["TextLog:text"])
    evals = [c for c, v in capture.rows if "eval/return" in v]
    assert [ln for ln in lines if ln.startswith("eval at step")] == [
        f"eval at step {c.step} (frame {c.frame}): return {v['eval/return']:.1f} +- "
        f"{v['eval/return_std']:.1f}" for c, v in capture.rows if "eval/return" in v]
    assert len(evals) == 2
    assert probe_rows == 2 * 4  # one row per probe state and evaluation, not one per evaluation


def test_the_camera_never_shows_another_evaluations_frame(run):
    """Every evaluation's episode has a camera row at its first frame (its own frames, or a
    placeholder where it was not rendered), each frame labelled along its top."""
    import io

    from PIL import Image
    from rerun.chunk import RrdReader

    workdir, capture, no_render = run
    if no_render:
        pytest.skip(no_render)
    rows = []
    for path in (p for _, p in segments(workdir)):
        for chunk in RrdReader(path).stream().to_chunks():
            if chunk.entity_path == "/eval/episode_0/camera" and not chunk.is_static:
                d = chunk.to_record_batch().to_pydict()
                rows += list(zip(d["frame"], d["EncodedImage:blob"]))
    rows.sort(key=lambda r: r[0])
    frames = [f for f, _ in rows]
    for clock, record in capture.episodes:
        assert clock.frame in frames  # the latest camera row in this episode is its own
        if not record.images:
            (blob,) = [b for f, b in rows if f == clock.frame]
            img = np.asarray(Image.open(io.BytesIO(bytes(blob[0]))).convert("RGB"), np.float64)
            assert np.abs(img[img.shape[0] // 2:] - 128).mean() < 3  # the grey placeholder
    clock, record = next((c, r) for c, r in capture.episodes if r.images)
    t, raw = record.images[0]
    blob = next(b for f, b in rows if f == clock.frame + t * record.frames_per_step)
    shown = np.asarray(Image.open(io.BytesIO(bytes(blob[0]))).convert("RGB"), np.float64)
    band = max(10, raw.shape[0] // 24) + 6
    assert np.abs(shown[:band] - raw[:band]).mean() > 20  # the label
    assert np.abs(shown[band + 4:] - raw[band + 4:]).mean() < 8  # the picture itself


def test_undefined_gag_series_are_not_logged_without_gag(tmp_path):
    """mu = 0 (ira_nogag): no GAG ratio or cosine in the metrics, no -Q apart from the
    actor loss in the recording; with mu > 0 all three are there."""
    from ira.loop import Trainer

    for algorithm, defined in (("ira_nogag", False), ("ira", True)):
        cfg = configlib.resolve(tiny_config(algorithm, num_steps=150, eval_every=150,
                                            log_every=10, **{
                                                "logging.rerun.enabled": True,
                                                "logging.probes.num": 0,
                                                # each algorithm's own mu (tiny_config
                                                # writes the paper's out)
                                                "ira.mu_start": None, "ira.mu_end": None}))
        assert (cfg.ira.mu_start > 0) == defined
        workdir = str(tmp_path / algorithm)
        os.makedirs(workdir)

        logger, hooks = sinks.build(cfg, workdir, seed=0)
        capture = Capture()
        logger.sinks.append(capture)
        trainer = Trainer(cfg, workdir, 0, "cpu", logger, hooks)
        trainer.run()
        trainer.close()
        logger.close()
        actor_rows = [v for _, v in capture.rows if "train/actor_loss" in v]
        assert actor_rows
        for v in actor_rows:
            assert ("ira/gag_cosine" in v) == defined and ("ira/gag_grad_ratio" in v) == defined
        rows = read_rrd([p for _, p in segments(workdir)])[0]
        assert (rows["/train/actor_q_loss"] > 0) == defined
