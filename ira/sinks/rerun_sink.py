"""Rerun sink: `<workdir>/recording-<segment>.rrd`, one recording split into segments.

Timelines: `step` (policy steps), `frame` (simulator frames) and `update` (gradient
updates), all three on every row. Entities:

- every scalar key as its own entity (`train/critic_loss`, `eval/overestimation`, ...), plus
  `train/actor_q_loss` = actor_loss - gag_loss, so the actor's -Q term and GAG plot apart
  (the critic's TD and RDE terms arrive apart already, as td_loss and rde_loss);
- a recorded evaluation episode under `eval/episode_<i>/`: reward, discount, mc_return,
  q/q1..qE (PPO's V on q/q1, named V), q/min (E > 1: one critic, DDPG's or PPO's V, has
  no minimum over critics),
  action and obs (one series per dimension), neighbours/distance and neighbours/target_q
  (one series per neighbour), neighbours/opt and /sub (indices; K > 1), and
  `camera` (JPEG). Its rows sit on the `frame` timeline at the evaluation's frame plus the
  frame within the episode (`step` and `update` stay at the evaluation's values), so
  evaluations follow each other without overlapping;
- the 3D scene of episode 0 under `world/` (see `ira/sinks/scene.py`);
- retrieval probes under `probes/p<j>/`; text lines under `log`.

Segments: `position()` (called at every checkpoint) closes the open segment, so each
segment holds exactly what happened between two checkpoints. On resume, `truncate()` deletes
the segments written after the checkpoint and the run goes on in a new one with the same
recording id: `rerun <workdir>/recording-*.rrd` shows one continuous recording without
duplicates. A segment is opened lazily on the first row, so a resume never leaves an empty
file behind. Per-step series go out with `send_columns` (one call per entity and episode).
"""

from __future__ import annotations

import dataclasses
import errno
import glob
import os
import re
import uuid
from typing import Any

import numpy as np

# Rerun's own log lines for a failed file write (a full disk) would come before the one-line
# error `ira.main` prints for it (the failure reaches us as a RuntimeError, see
# `_WriteErrors`); a user's RUST_LOG wins. Must be set before rerun is first imported.
os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=off,"
                      "re_log_encoding::rrd::encoder=off,re_sdk::recording_stream=off")
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

from ira import logger as logger_lib  # noqa: E402
from ira import metric_keys as mk  # noqa: E402
from ira.logger import Clock, EpisodeRecord, Sink  # noqa: E402
from ira.sinks import scene as scene_lib  # noqa: E402
from ira.sinks.media import encode_jpeg  # noqa: E402, F401 (also re-exported for the tools)

_SEGMENT = re.compile(r"recording-(\d{4,})\.rrd$")


def segment_path(workdir: str, segment: int) -> str:
    return os.path.join(workdir, f"recording-{segment:04d}.rrd")


def segments(workdir: str) -> list[tuple[int, str]]:
    """(index, path) of the run's segments, in order."""
    out = []
    for path in glob.glob(os.path.join(workdir, "recording-*.rrd")):
        m = _SEGMENT.search(os.path.basename(path))
        if m:
            out.append((int(m.group(1)), path))
    return sorted(out)




# Ten colours that stay apart on a light background (Tableau 10), in order of use per plot.
PALETTE = np.array([(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40),
                    (148, 103, 189), (140, 86, 75), (227, 119, 194), (127, 127, 127),
                    (188, 189, 34), (23, 190, 207)], np.uint8)
EPISODE = "eval/episode_0"  # the recorded episode the Evaluation tab shows


@dataclasses.dataclass(frozen=True)
class Plot:
    """One time-series view: its series (entity path, legend name) in colour order, a glob
    of further entities (coloured after them as they appear), the legend's corner (None:
    no legend, the title names the one series), the bounds of a quantity that cannot leave
    them (a share, a cosine: the y axis then spans them with a band above for the legend,
    `y_range`), the run tags (`Layout`) of the runs that log its metrics (empty: every run),
    titles for runs with a given tag (the first that matches; `name` otherwise) and legend
    names for runs with a given tag, (tag, path, name) (PPO's V on q/q1).

    Rerun 0.41's blueprint places a legend only in one of the plot's four corners, inside
    the data area (`rrb.PlotLegend(corner, visible)`), so legends are kept off the data by
    short names (`LABEL_MAX`), the corner that the quantity's course leaves free (curves
    that rise from a zero-initialised start: the top left) and, for bounded quantities, an
    axis with room above the bounds."""

    name: str
    series: tuple[tuple[str, str], ...]
    extra: str | None = None
    legend: str | None = "LeftTop"
    only: tuple[str, ...] = ()
    names: tuple[tuple[str, str], ...] = ()
    bounds: tuple[float, float] | None = None
    labels: tuple[tuple[str, str, str], ...] = ()

    def label(self, path: str, label: str, tags: frozenset[str]) -> str:
        """The legend name of series `path` (declared `label`) in a run with these tags."""
        return next((name for tag, p, name in self.labels if p == path and tag in tags),
                    label)

    def shown(self, tags: frozenset[str]) -> bool:
        return not self.only or bool(tags.intersection(self.only))

    def title(self, tags: frozenset[str]) -> str:
        return next((name for tag, name in self.names if tag in tags), self.name)

    @property
    def y_range(self) -> tuple[float, float] | None:
        """The y axis of a bounded quantity: its bounds, a small margin below, and above
        them LEGEND_BAND of the axis per legend row (or a small margin without a legend)."""
        if self.bounds is None:
            return None
        lo, hi = self.bounds
        span = hi - lo
        if self.legend is None:
            return lo - 0.04 * span, hi + 0.04 * span
        rows = len(self.series)  # a band of LEGEND_BAND of the axis per row
        # top - hi = rows * LEGEND_BAND * (top - bottom), bottom = lo - 0.04 span
        bottom = lo - 0.04 * span
        top = (hi - rows * LEGEND_BAND * bottom) / (1 - rows * LEGEND_BAND)
        return bottom, top


LABEL_MAX = 16  # characters of a legend name: a legend of them covers under a fifth of a plot
LEGEND_BAND = 0.15  # share of a plot's height a legend row takes (2 rows: the top 30 %)
TRAINING = (
    # Returns, Q and Q - MC return start low (a random policy, critics at zero) and rise:
    # the top left stays free.
    Plot("Returns", ((mk.EVAL_RETURN, "evaluation mean"),
                     (mk.TRAIN_EPISODE_RETURN, "training")), legend="LeftTop"),
    Plot("Critic loss (TD)", ((mk.TRAIN_CRITIC_LOSS, "critic loss"),
                              (mk.TRAIN_TD_LOSS, "TD"), (mk.TRAIN_RDE_LOSS, "RDE"),
                              (mk.TRAIN_INFONCE_LOSS, "InfoNCE"),
                              (mk.TRAIN_PEER_LOSS, "PEER"),
                              (mk.TRAIN_VALUE_LOSS, "PPO value loss")), legend="LeftTop",
         names=(("rde", "Critic loss = TD + RDE"), ("infonce", "Critic loss = TD + InfoNCE"),
                ("peer", "Critic loss = TD + PEER"), ("sac", "Critic loss (soft TD)"),
                ("mbpo", "Critic loss (soft TD, real and model data)"),
                ("ppo", "Value loss"))),
    Plot("Actor loss = -Q", ((mk.TRAIN_ACTOR_LOSS, "actor loss"),
                             (mk.TRAIN_ACTOR_Q_LOSS, "-Q"), (mk.TRAIN_GAG_LOSS, "GAG"),
                             (mk.TRAIN_POLICY_LOSS, "PPO policy loss")),
         legend="LeftBottom",
         names=(("best_of_k", "Actor loss = -Q + GAG"),
                ("nearest", "Actor loss = -Q + pull to the nearest action"),
                ("sac", "Actor loss = alpha log pi - min Q"),
                ("mbpo", "Actor loss = alpha log pi - min Q"),
                ("ppo", "Policy loss (clipped surrogate)"))),
    Plot("Policy: entropy and temperature", (
        (mk.TRAIN_ENTROPY, "entropy"), (mk.TRAIN_ALPHA, "SAC temperature"),
        (mk.TRAIN_TEMPERATURE_LOSS, "SAC alpha loss"),
        (mk.TRAIN_APPROX_KL, "PPO approx. KL"), (mk.TRAIN_CLIP_FRACTION, "PPO clip share"),
        (mk.TRAIN_EXPLAINED_VARIANCE, "PPO expl. var."),
        (mk.TRAIN_STD, "PPO action std")), legend="LeftTop",
         only=("sac", "mbpo", "ppo"),
         names=(("ppo", "Policy: entropy, action std, KL, clipping"),)),
    Plot("Q means", ((mk.TRAIN_Q1, "Q1 (batch)"), (mk.TRAIN_Q2, "Q2 (batch)"),
                     (mk.TRAIN_TARGET_Q, "TD target"), (mk.EVAL_Q_MEAN, "eval min-Q"),
                     (mk.EVAL_MC_RETURN_MEAN, "eval MC return"),
                     (mk.IRA_NEIGHBOUR_Q_MEAN, "neighbours' Q"),
                     (mk.TRAIN_VALUE_MEAN, "PPO value")), legend="LeftTop",
         names=(("ppo", "Values"),)),
    Plot("Critic: Q1's last hidden layer at (s, pi(s))", (
        (mk.TRAIN_Q1_ACTIVE_UNITS, "units on, median"),
        (mk.TRAIN_Q1_SILENT_STATES, "states, all off")),
         legend="RightTop", only=("td3", "alh"), bounds=(0.0, 1.0)),
    Plot("Q - MC return (evaluation)", (
        (mk.EVAL_HEAD_GAP, "complete returns"),
        (mk.EVAL_OVERESTIMATION, "whole episode")), legend="LeftTop",
         names=(("ppo", "Value - MC return (evaluation)"),)),
    Plot("mu and retrieval", ((mk.TRAIN_MU, "mu"),), extra=mk.IRA_PREFIX, legend="LeftTop",
         only=("retrieval",)),
    Plot("GAG against the policy gradient", (
        (mk.IRA_GAG_GRAD_RATIO, "|dGAG|/|dQ1| med"),
        (mk.IRA_OPT_GAIN, "Q'(a_opt)-Q'(pi)")), legend="RightTop",
         only=("retrieval",), names=(("nearest", "The pull to the nearest action against "
                                                 "the policy gradient"),)),
    Plot("Cosine of GAG's pull and Q ascent (median)", ((mk.IRA_GAG_COSINE, "cosine"),),
         legend=None, only=("retrieval",), bounds=(-1.0, 1.0),
         names=(("nearest", "Cosine of the pull and Q ascent (median)"),)),
    Plot("ALH: hypothesis model", (), extra=mk.ALH_PREFIX, legend="LeftTop", only=("alh",)),
    # MBPO's metrics differ in scale by 1e5 (MSE ~0.1, buffer sizes ~1e5): a view per scale.
    Plot("MBPO: dynamics model error (elites)", ((mk.MBPO_HOLDOUT_MSE, "held-out MSE"),
                                                 (mk.MBPO_TRAIN_MSE, "training MSE")),
         legend="RightTop", only=("mbpo",)),
    Plot("MBPO: model NLL and log-variance bounds", (
        (mk.MBPO_HOLDOUT_NLL, "held-out NLL"), (mk.MBPO_TRAIN_NLL, "training NLL"),
        (mk.MBPO_MAX_LOG_VAR, "max log-var"),
        (mk.MBPO_MIN_LOG_VAR, "min log-var")), legend="RightTop", only=("mbpo",)),
    Plot("MBPO: rollouts", ((mk.MBPO_ROLLOUT_LENGTH, "rollout length"),
                            (mk.MBPO_MODEL_REWARD_MEAN, "model reward")),
         legend="RightTop", only=("mbpo",)),
    Plot("MBPO: epochs per model fit", ((mk.MBPO_MODEL_EPOCHS, "epochs"),), legend=None,
         only=("mbpo",)),
    Plot("MBPO: data", ((mk.MBPO_MODEL_BUFFER_SIZE, "model buffer"),
                        (mk.MBPO_TRANSITIONS, "real fitted on")),
         legend="LeftTop", only=("mbpo",)),
)
# At the cursor's default place, the end of the latest data (the time panel follows it),
# an episode-scoped plot holds its episode in the left half of its window
# (`_episode_window`): the legends go to the right.
EVALUATION = (
    Plot("Reward", ((f"{EPISODE}/reward", "reward"),), legend=None),
    # PPO's one value head is the state value V(s_t), logged on q/q1 (EpisodeRecord.q).
    Plot("Q vs MC return", ((f"{EPISODE}/q/q1", "Q1"), (f"{EPISODE}/q/q2", "Q2"),
                            (f"{EPISODE}/q/min", "min Q"),
                            (f"{EPISODE}/mc_return", "MC return")),
         extra=f"{EPISODE}/q/", legend="RightTop", names=(("ppo", "V vs MC return"),),
         labels=(("ppo", f"{EPISODE}/q/q1", "V"),)),
)


@dataclasses.dataclass(frozen=True)
class Layout:
    """What a run's recording holds, so that its default layout shows only views it fills.

    tags: the run's algorithm name and learner (`configlib.AlgorithmSpec.learner`), and for
    the algorithms that retrieve "retrieval", their anchor ("best_of_k" for IRA's family,
    "nearest" for NNTD3) and IRA's critic term ("rde" or "infonce"), "peer" for PEER;
    num_probes: probe columns (0: no Probes tab); episode: a replayed episode alone (no
    training curves, no probes)."""

    tags: frozenset[str] = frozenset({"ira", "td3", "retrieval", "best_of_k", "rde"})
    num_probes: int = 0
    episode: bool = False

    @classmethod
    def of(cls, config, num_probes: int) -> Layout:
        """The layout of a run with this (resolved) config; `config` may be a ConfigDict or
        the dict of a run's config.json."""
        from ml_collections import config_dict

        from ira import configlib

        if not isinstance(config, config_dict.ConfigDict):
            config = config_dict.ConfigDict(config)
        spec = configlib.spec_of(config)
        tags = {config.algorithm, spec.learner}
        if spec.retrieval:
            tags |= {"retrieval", spec.anchor}
            if spec.anchor == "best_of_k" and config.ira.representation != "none":
                tags.add(config.ira.representation)
        if spec.peer:
            tags.add("peer")
        # PPO keeps no replay buffer, so nothing is probed.
        return cls(frozenset(tags), 0 if spec.learner == "ppo" else num_probes)

    @property
    def ranks(self) -> bool:
        """Whether probes carry the neighbours' target-Q, a_opt and a_sub (IRA's family)."""
        return "best_of_k" in self.tags


# Eye of the 3D view: orbiting world/focus (the torso) from the side, slightly above; its
# distance is the body's (`View`, `ira/sinks/framing.py`).
EYE_OFFSET = np.array([1.0, -4.0, 1.0])
EYE_TARGET = np.array([0.0, 0.0, 0.5])
ACTION_PANELS = 4  # the Evaluation tab's action plots at most
LEGEND_MAX = 3  # series per plot whose legend fits beside the data


@dataclasses.dataclass(frozen=True)
class View:
    """What the Evaluation tab's layout needs from the episodes: the 3D eye (target and
    distance along EYE_OFFSET), the tracked box's half-size around world/focus, the length
    of an evaluation episode in frames (the per-step plots show one episode's worth around
    the time cursor) and the number of action dimensions (its plots). Known from the run's
    first recorded episode; `View()` before that."""

    target: tuple[float, float, float] = tuple(EYE_TARGET)
    distance: float = float(np.linalg.norm(EYE_OFFSET))
    half: float = 1.0
    episode_frames: int | None = None
    action_dims: int | None = None

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.target) + self.distance * EYE_OFFSET / np.linalg.norm(EYE_OFFSET)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> View:
        if not d:
            return cls()
        return cls(tuple(d["target"]), float(d["distance"]), float(d["half"]),
                   d.get("episode_frames"), d.get("action_dims"))


def action_groups(dims: int | None) -> list[tuple[int, int]]:
    """[start, stop) of the action dimensions in each action plot: one plot for up to
    LEGEND_MAX dimensions, at most ACTION_PANELS plots."""
    if not dims:
        return [(0, 0)]
    n = min(ACTION_PANELS, -(-dims // LEGEND_MAX))
    per = -(-dims // n)
    return [(a, min(a + per, dims)) for a in range(0, dims, per)]


def action_path(group: tuple[int, int]) -> str:
    a, b = group
    return f"action/a{a}" if b - a == 1 else f"action/a{a}-a{b - 1}"


def _whole_timeline() -> rrb.TimeAxis:
    """An x axis over the entire timeline (Rerun's default is the cursor +- a window)."""
    return rrb.TimeAxis(view_range=rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                end=rrb.TimeRangeBoundary.infinite()))


def _episode_window(frames: int | None) -> rrb.TimeAxis:
    """An x axis over one episode's worth of frames on either side of the time cursor:
    the evaluation at the cursor, whole, and no other (evaluations lie further apart)."""
    if not frames:
        return _whole_timeline()
    return rrb.TimeAxis(view_range=rr.TimeRange(
        start=rrb.TimeRangeBoundary.cursor_relative(seq=-frames),
        end=rrb.TimeRangeBoundary.cursor_relative(seq=frames)))


def _plot_view(plot: Plot, tags: frozenset[str] = frozenset(),
               axis: rrb.TimeAxis | None = None) -> rrb.TimeSeriesView:
    contents = [f"/{path}" for path, _ in plot.series]
    if plot.extra:
        contents.append(f"/{plot.extra}**")
        contents += [f"- /{path}" for other in TRAINING + EVALUATION if other is not plot
                     for path, _ in other.series if path.startswith(plot.extra)]
    legend = rrb.PlotLegend(visible=False) if plot.legend is None else \
        rrb.PlotLegend(corner=plot.legend, visible=True)
    y_range = plot.y_range
    return rrb.TimeSeriesView(name=plot.title(tags), contents=contents,
                              axis_x=axis or _whole_timeline(), plot_legend=legend,
                              axis_y=None if y_range is None else
                              rrb.ScalarAxis(range=y_range))


def _probe_column(j: int, layout: Layout) -> rrb.Vertical:
    """The views of probe state j: the retrieved neighbours and pi against a_opt / a_sub
    for the algorithms that retrieve, pi and Q(s, pi(s)) for the others."""
    p = f"/probes/p{j}"
    hidden = rrb.PlotLegend(visible=False)
    if "retrieval" not in layout.tags:
        return rrb.Vertical(
            rrb.TimeSeriesView(name=f"p{j}: pi(s) per action dim",
                               contents=[f"{p}/action/**"], axis_x=_whole_timeline(),
                               plot_legend=hidden),
            rrb.TimeSeriesView(name=f"p{j}: Q(s, pi(s)) per critic",
                               contents=[f"{p}/q_pi"], axis_x=_whole_timeline(),
                               plot_legend=hidden))
    views = [rrb.BarChartView(name=f"p{j}: neighbour distances",
                              origin=f"{p}/neighbours/distance", plot_legend=hidden)]
    if layout.ranks:
        views.append(rrb.BarChartView(name=f"p{j}: neighbour target-Q",
                                      origin=f"{p}/neighbours/target_q", plot_legend=hidden))
    label = "a_opt, a_sub (thin)" if layout.ranks else "nearest (thin)"
    views.append(rrb.TimeSeriesView(name=f"p{j}: pi (thick), {label}",
                                    contents=[f"{p}/action/**"], axis_x=_whole_timeline(),
                                    plot_legend=hidden))
    return rrb.Vertical(*views)


def blueprint(layout: Layout, active_tab: int | None = None,
              view: View | None = None) -> rrb.Blueprint:
    """The default layout: training curves, the evaluation rollout, the retrieval probes,
    the log (a replayed episode: the rollout and the log); only the views that the run's
    algorithm fills (`Layout`); `active_tab` opens another tab than the first.

    The training plots span the whole timeline, the evaluation plots one episode's worth
    of frames on either side of the time cursor (`View.episode_frames`), the time panel
    follows the latest data (the file opens at its end, not at frame 0 playing), and the
    3D view tracks the body from the distance that frames it (`View`, `framing.py`)."""
    view = view or View()
    scene = rrb.Spatial3DView(
        name="Scene (physics; the grid is the floor, 0.5 m)", origin="/world",
        eye_controls=rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=view.position,
                                       look_target=np.asarray(view.target),
                                       eye_up=[0.0, 0.0, 1.0],
                                       tracking_entity=f"/world/{scene_lib.FOCUS}"),
        line_grid=rrb.LineGrid3D(visible=True, spacing=0.5, color=[90, 90, 90, 110],
                                 plane=rr.components.Plane3D.XY),
        background=[205, 210, 218])
    window = _episode_window(view.episode_frames)
    actions = []
    for group in action_groups(view.action_dims):
        a, b = group
        label = "Action" if view.action_dims is None else (
            f"Action a{a}" if b - a == 1 else f"Action a{a}..a{b - 1}")
        contents = [f"/{EPISODE}/action/**"] if view.action_dims is None else \
            [f"/{EPISODE}/{action_path(group)}"]
        actions.append(rrb.TimeSeriesView(
            name=label, contents=contents, axis_x=window,
            plot_legend=rrb.PlotLegend(corner="RightTop",  # see EVALUATION
                                       visible=view.action_dims is not None and
                                       1 < b - a <= LEGEND_MAX)))
    camera = rrb.Spatial2DView(name="Camera (labelled with its evaluation's step)",
                               origin=f"/{EPISODE}/camera")
    # Rerun lists a legend's names one per row, and cuts off the rows a view is too short
    # for: a view of 1.5 shares holds LEGEND_MAX (3) rows at 1600x1000, so the Q plot, with
    # its 4 (Q1, Q2, min Q, MC return), gets a quarter of the column, whatever the actions'.
    action_shares = [2 if len(actions) == 1 else 1.5] * len(actions)
    q_share = max(2.0, (3 + 2 + sum(action_shares)) / 3)
    evaluation = rrb.Horizontal(
        scene,
        rrb.Vertical(camera, *[_plot_view(p, layout.tags, axis=window) for p in EVALUATION],
                     *actions, row_shares=[3, 2, q_share] + action_shares),
        column_shares=[3, 2], name="Evaluation")
    tabs = []
    if not layout.episode:
        tags = layout.tags
        tabs.append(rrb.Grid(*[_plot_view(p, tags) for p in TRAINING if p.shown(tags)],
                             name="Training"))
    tabs.append(evaluation)
    if layout.num_probes and not layout.episode:
        columns = [_probe_column(j, layout) for j in range(layout.num_probes)]
        if "retrieval" in layout.tags:  # with the log naming each probe's neighbours
            tabs.append(rrb.Vertical(rrb.Horizontal(*columns),
                                     rrb.TextLogView(name="Probe log", origin="/probes/log"),
                                     row_shares=[4, 1], name="Probes"))
        else:
            tabs.append(rrb.Horizontal(*columns, name="Probes"))
    tabs.append(rrb.TextLogView(name="Log", origin="/log"))
    return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=active_tab),
                         rrb.TimePanel(timeline="frame", play_state="following"),
                         rrb.SelectionPanel(state="collapsed"), collapse_panels=False)


def series_styles(values_by_path: dict[str, int], tags: frozenset[str] = frozenset()
                  ) -> dict[str, tuple[list, list[str]]]:
    """entity path -> (colours, names) of its series, for the paths in `values_by_path`
    (path -> number of series in it): the declared plots' colours by position (names as
    the run's tags give them, `Plot.label`), further series of a plot's glob after them,
    anything else by its own dimension."""
    out = {}
    for plot in TRAINING + EVALUATION:
        for i, (path, label) in enumerate(plot.series):
            if path in values_by_path:
                out[path] = ([PALETTE[i % len(PALETTE)]], [plot.label(path, label, tags)])
        if plot.extra:
            elsewhere = {p for other in TRAINING + EVALUATION for p, _ in other.series}
            extra = sorted(p for p in values_by_path
                           if p.startswith(plot.extra) and p not in elsewhere)
            for i, path in enumerate(extra, start=len(plot.series)):
                out[path] = ([PALETTE[i % len(PALETTE)]], [path[len(plot.extra):]])
    for path, n in values_by_path.items():
        if path not in out and n > 1:
            name = path.rsplit("/", 1)[-1]
            out[path] = ([PALETTE[d % len(PALETTE)] for d in range(n)],
                         [f"{name}[{d}]" for d in range(n)])
    return out


_ACTION_GROUP = re.compile(r"/action/a(\d+)(?:-a(\d+))?$")
DISTANCE_COLOUR, TARGET_Q_COLOUR = PALETTE[0], PALETTE[2]  # the probes' bar charts


def _action_styles(path: str) -> tuple[list, list[str]] | None:
    """An action group's series (`action_path`): each dimension's own colour and name."""
    m = _ACTION_GROUP.search(path)
    if not m:
        return None
    a = int(m.group(1))
    b = int(m.group(2)) if m.group(2) else a
    return [PALETTE[d % len(PALETTE)] for d in range(a, b + 1)], [f"a{d}" for d in
                                                                  range(a, b + 1)]


def label_frame(image: np.ndarray, text: str) -> np.ndarray:
    """A copy of [H, W, 3] uint8 `image` with `text` on a dark band along its top."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(image)
    draw = ImageDraw.Draw(img)
    size = max(10, img.height // 24)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        font = ImageFont.load_default()
    draw.rectangle([0, 0, img.width, size + 6], fill=(20, 20, 20))
    draw.text((4, 2), text, fill=(255, 255, 255), font=font)
    return np.asarray(img)


def placeholder_frame(height: int, width: int, text: str) -> np.ndarray:
    """A grey frame that says why there is no picture."""
    return label_frame(np.full((height, width, 3), 128, np.uint8), text)


class RerunSink(Sink):
    def __init__(self, workdir: str, app_id: str, jpeg_quality: int, layout: Layout,
                 scene_source=None, properties: dict[str, str] | None = None,
                 single_file: str | None = None, render=None, console_every: int = 0):
        """layout: what the run logs (`Layout.of(config, probes)`), for the default layout;
        scene_source: an object whose `.scene` (a `Scene` or None) describes the model, or
        whose `.primitives` (a list of `scene.Primitive`) are drawn instead (replays);
        single_file: write exactly this .rrd, a replayed episode, instead of the workdir's
        segments (tools); render: the run's `RenderSettings` when it renders frames (an
        evaluation without frames then shows a placeholder saying so); console_every: the
        console's summary-line cadence, whose lines the Log tab repeats."""
        self.workdir = workdir
        self.single_file = single_file
        self.app_id = app_id
        self.jpeg_quality = jpeg_quality
        self.layout = dataclasses.replace(layout, episode=True) if single_file else layout
        self.scene_source = scene_source
        self.properties = properties or {}
        self.render = render if render is not None and render.enabled else None
        self.console_every = console_every
        existing = segments(workdir) if single_file is None else []
        self.segment = existing[-1][0] + 1 if existing else 0
        self.recording_id = uuid.uuid4().hex
        self.rec: rr.RecordingStream | None = None
        self.view: View | None = None  # known from the run's first recorded episode
        self._scene_logged = False
        self._styled: set[str] = set()  # entity paths whose series style this segment has
        self._pending: dict[str, list[tuple]] = {}  # scalar key -> [(step, frame, update, v)]
        self._pending_text: list[tuple[Clock, str]] = []
        self._pending_rows = 0
        self._last_line = -1  # the step of the last repeated console summary line
        self.max_pending = 2048  # buffered values before they are sent regardless

    @property
    def path(self) -> str:
        return self.single_file or segment_path(self.workdir, self.segment)

    # ------------------------------------------------------------------ segments
    def _stream(self) -> rr.RecordingStream:
        """The open segment; a new one starts with the one copy of the layout it holds.

        Every segment carries the layout (~0.3 MB, ~110 chunks of ~2.7 KB: Arrow's schema
        per chunk), so that one segment opened alone opens as the run does, and because
        Rerun 0.41's viewer, given the run's segments together, opens with its own
        heuristic layout when the last one has none (seen with `tools/screenshot_recording.py`
        on a run whose "done" line alone was in a segment without it, issue 43); opened
        together, the viewer keeps one layout per application id."""
        if self.rec is None:
            rec = rr.RecordingStream(self.app_id, recording_id=self.recording_id)
            with self._writing():
                rec.save(self.path, default_blueprint=self._blueprint())
            props = {"segment": str(self.segment), **self.properties}
            rec.send_property("run", rr.AnyValues(**props))
            self.rec, self._scene_logged, self._styled = rec, False, set()
        return self.rec

    def _writing(self):
        return _WriteErrors(self)

    def _at(self, clock: Clock) -> rr.RecordingStream:
        rec = self._stream()
        rec.set_time("step", sequence=clock.step)
        rec.set_time("frame", sequence=clock.frame)
        rec.set_time("update", sequence=clock.update)
        return rec

    def _style(self, values_by_path: dict[str, int], widths: float | None = None) -> None:
        """Logs (static, once per segment) the colours and legend names of new series."""
        new = {p: n for p, n in values_by_path.items() if p not in self._styled}
        if not new:
            return
        rec = self._stream()
        styles = series_styles(new, self.layout.tags)
        for path in new:
            action = _action_styles(path)
            if action is not None:
                styles[path] = action
        for path, (colors, names) in styles.items():
            rec.log(path, rr.SeriesLines(colors=colors, names=names,
                                         widths=None if widths is None else
                                         [widths] * len(colors)), static=True)
        self._styled.update(new)

    def flush(self) -> None:
        self._send_pending()
        if self.rec is not None:
            with self._writing():
                self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)

    def close(self) -> None:
        """Ends the writing (what is still buffered first)."""
        self._send_pending()
        if self.rec is not None:
            rec, self.rec = self.rec, None
            with self._writing():
                rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
                rec.disconnect()  # writes the footer

    def position(self) -> dict[str, Any]:
        """Closes the open segment: what follows goes to the next one."""
        self._send_pending()  # rows logged before the checkpoint belong to this segment
        if self.rec is not None:
            self.close()
            self.segment += 1
        return {"segment": self.segment, "recording_id": self.recording_id,
                "view": None if self.view is None else self.view.to_dict()}

    def truncate(self, position: dict[str, Any]) -> None:
        """Drops the segments written after the checkpoint; continues its recording id."""
        self._pending, self._pending_text, self._pending_rows = {}, [], 0
        self.close()
        for index, path in segments(self.workdir):
            if index >= position["segment"]:
                os.remove(path)
        self.segment = int(position["segment"])
        self.recording_id = position["recording_id"]
        if position.get("view"):
            self.view = View.from_dict(position["view"])

    # ------------------------------------------------------------------ hooks
    def scalars(self, clock: Clock, values: dict[str, float]) -> None:
        """Buffered, and sent per key as one column at each evaluation, flush and close:
        one chunk per key per evaluation instead of one per row (a chunk costs ~2 KB).
        Until the run's first recorded episode nothing is written: the segment's layout
        (its first bytes) needs the episode (`View`). The console's summary lines go to
        the log too."""
        if mk.TRAIN_ACTOR_LOSS in values and mk.TRAIN_GAG_LOSS in values and \
                values.get(mk.TRAIN_MU, 1.0) != 0:  # mu = 0: -Q is the actor loss itself
            values = {**values, mk.TRAIN_ACTOR_Q_LOSS:
                      values[mk.TRAIN_ACTOR_LOSS] - values[mk.TRAIN_GAG_LOSS]}
        row = (clock.step, clock.frame, clock.update)
        for key, value in values.items():
            self._pending.setdefault(key, []).append((*row, value))
        self._pending_rows += len(values)
        line = None
        if mk.EVAL_RETURN in values:
            line = logger_lib.eval_line(clock, values)
        elif logger_lib.summary_due(self.console_every, clock.step, self._last_line, values):
            self._last_line = clock.step
            line = logger_lib.summary_line(clock, values)
        if line is not None:
            self._pending_text.append((clock, line))
        if self._pending_rows >= self.max_pending and (self.rec is not None or self.view):
            self._send_pending()

    def _send_pending(self) -> None:
        if not self._pending and not self._pending_text:
            return
        rec = self._stream()
        self._style(dict.fromkeys(self._pending, 1))
        for key, rows in self._pending.items():
            a = np.array(rows, np.float64)  # [N, 4]: step, frame, update, value
            rec.send_columns(key, indexes=[
                rr.TimeColumn(name, sequence=a[:, i].astype(np.int64))
                for i, name in enumerate(("step", "frame", "update"))],
                columns=rr.Scalars.columns(scalars=a[:, 3]))
        text, self._pending_text = self._pending_text, []
        for clock, message in text:
            self._at(clock).log("log", rr.TextLog(message))
        self._pending, self._pending_rows = {}, 0

    def text(self, clock: Clock, message: str) -> None:
        if self.rec is None:  # written with the segment's first rows
            self._pending_text.append((clock, message))
            return
        self._at(clock).log("log", rr.TextLog(message))

    def _learn_view(self, record: EpisodeRecord) -> None:
        """The run's `View`, from its first recorded episode (kept across segments and, in
        the checkpoint, across resumes)."""
        if self.view is not None:
            return
        from ira.sinks import framing

        frames = getattr(self.scene_source, "episode_frames", None) or \
            record.length * record.frames_per_step
        prims, names, focus = self._scene_parts()
        view = View(episode_frames=int(frames), action_dims=int(record.action.shape[1]))
        if prims is not None and record.body_pos is not None and focus is not None:
            points = framing.world_points(prims, names, record.body_pos, record.body_quat)
            track = record.body_pos[:, focus].astype(np.float64)
            half = framing.reach(points, track)
            view = dataclasses.replace(
                view, target=tuple(float(v) for v in track[0]), half=half,
                distance=framing.eye_distance(half))
        self.view = view

    def _scene_parts(self):
        """(primitives, body names (column b of body_pos is names[b]), focus column) of the
        3D scene, or Nones without one."""
        scene = getattr(self.scene_source, "scene", None)
        replay = getattr(self.scene_source, "primitives", None)  # a replayed MCAP scene
        if scene is not None:
            return scene.primitives(), scene.body_names, scene.focus if scene.focus else None
        if replay is not None:
            names = self.scene_source.body_names
            focus = self.scene_source.focus
            return replay, names, names.index(focus) if focus in names else None
        return None, None, None

    def episode(self, clock: Clock, record: EpisodeRecord) -> None:
        """The episode's per-step series on the frame timeline, from the evaluation's frame
        on. A recursive Clear one frame before it ends the previous evaluation's lines, so
        plots over the whole run draw no line across the gap between two evaluations."""
        self._learn_view(record)
        self._send_pending()
        rec = self._at(clock)
        T, fps = record.length, record.frames_per_step
        prefix = f"eval/episode_{record.index}"
        if clock.frame > 0:
            rec.set_time("frame", sequence=clock.frame - 1)
            rec.log(prefix, rr.Clear(recursive=True))
            rec.set_time("frame", sequence=clock.frame)

        def times(t: np.ndarray) -> list:
            n = len(t)
            return [rr.TimeColumn("frame", sequence=clock.frame + t * fps),
                    rr.TimeColumn("step", sequence=np.full(n, clock.step)),
                    rr.TimeColumn("update", sequence=np.full(n, clock.update))]

        steps = times(np.arange(T))
        series_values = {}

        def series(path: str, values: np.ndarray) -> None:  # values [T] or [T, D]
            values = np.asarray(values, np.float64)
            series_values[f"{prefix}/{path}"] = 1 if values.ndim == 1 else values.shape[1]
            rec.send_columns(f"{prefix}/{path}", indexes=steps,
                             columns=rr.Scalars.columns(scalars=values))

        series("reward", record.reward)
        series("discount", record.discount)
        series("mc_return", record.mc_return)
        for e in range(record.q.shape[1]):
            series(f"q/q{e + 1}", record.q[:, e])
        if record.q.shape[1] > 1:  # one critic (DDPG; PPO's V) has no min over critics
            series("q/min", record.q.min(axis=1))
        for a, b in action_groups(record.action.shape[1]):
            group = record.action[:, a:b]
            series(action_path((a, b)), group[:, 0] if b - a == 1 else group)
        series("obs", record.obs)
        if record.distances is not None:
            series("neighbours/distance", record.distances)
        if record.neighbour_q is not None:
            series("neighbours/target_q", record.neighbour_q)
            series("neighbours/opt", record.neighbour_opt)
            if record.neighbour_q.shape[1] > 1:  # a_sub is undefined with one neighbour
                series("neighbours/sub", record.neighbour_sub)
        self._style(series_values)
        if record.index == 0:
            self._log_camera(rec, record, times, clock)
        if record.index == 0 and record.body_pos is not None:
            self._log_scene(rec, steps, record)
        with self._writing():
            rec.flush()  # a crash loses at most the evaluation in flight

    def _log_camera(self, rec, record: EpisodeRecord, times, clock: Clock) -> None:
        """The frames, each labelled with its evaluation's step and episode step; an
        evaluation that was not rendered gets a placeholder at its first frame saying so,
        so the panel never shows another evaluation's picture."""
        if record.images:
            t = np.array([i for i, _ in record.images])
            blobs = [encode_jpeg(label_frame(img, f"eval at step {clock.step}, t = {i}"),
                                 self.jpeg_quality) for i, img in record.images]
        elif self.render is not None:
            t = np.array([0])
            blobs = [encode_jpeg(placeholder_frame(
                self.render.height, self.render.width,
                f"eval at step {clock.step}: not rendered (render.every_evals = "
                f"{self.render.every_evals})"), self.jpeg_quality)]
        else:
            return
        rec.send_columns(f"eval/episode_{record.index}/camera", indexes=times(t),
                         columns=rr.EncodedImage.columns(blob=blobs,
                                                         media_type=["image/jpeg"] * len(t)))

    def _log_scene(self, rec, steps: list, record: EpisodeRecord) -> None:
        """The shapes once per segment (but the floors: `framing.drawn`), with world/focus
        spanning the body's reach, then the poses."""
        from ira.sinks import framing

        first = not self._scene_logged
        scene = getattr(self.scene_source, "scene", None)
        replay = getattr(self.scene_source, "primitives", None)  # a replayed MCAP scene
        half = self.view.half if self.view is not None else 1.0
        if scene is not None:
            if first:
                scene_lib.log_primitives(rec, framing.drawn(scene.primitives()), half)
            scene.log_poses(rec, steps, record.body_pos, record.body_quat)
        elif replay is not None:
            if first:
                scene_lib.log_primitives(rec, framing.drawn(replay), half)
            names = self.scene_source.body_names  # column b of body_pos is body_names[b]
            scene_lib.log_poses(rec, steps, {n: b for b, n in enumerate(names) if b},
                                record.body_pos, record.body_quat, self.scene_source.focus)
        else:
            return
        self._scene_logged = True

    def _blueprint(self) -> rrb.Blueprint:
        return blueprint(self.layout, view=self.view)

    def probe(self, clock: Clock, data: dict[str, Any]) -> None:
        """data: pi [P, A], q_pi [P, E], and when the algorithm retrieves: distances [P, K],
        a_opt [P, A], and for K > 1 target_q [P, K], opt [P], sub [P], a_sub [P, A].
        pi, a_opt and a_sub share a colour per action dimension; pi is drawn widest. The
        probe log gets one row per probe."""
        self._send_pending()
        rec = self._at(clock)
        lines = []
        A = data["pi"].shape[1]
        for j in range(data["pi"].shape[0]):
            p = f"probes/p{j}"
            self._style({f"{p}/action/pi": A}, widths=3.0)
            rec.log(f"{p}/action/pi", rr.Scalars(data["pi"][j]))
            rec.log(f"{p}/q_pi", rr.Scalars(data["q_pi"][j]))
            if "distances" not in data:
                continue
            rec.log(f"{p}/neighbours/distance", rr.BarChart(data["distances"][j],
                                                            color=DISTANCE_COLOUR))
            self._style({f"{p}/action/a_opt": A}, widths=1.5)
            rec.log(f"{p}/action/a_opt", rr.Scalars(data["a_opt"][j]))
            line = f"p{j}: pi={np.round(data['pi'][j].astype(np.float64), 3).tolist()}"
            if "target_q" in data:
                opt, sub = int(data["opt"][j]), int(data["sub"][j])
                rec.log(f"{p}/neighbours/target_q", rr.BarChart(data["target_q"][j],
                                                                color=TARGET_Q_COLOUR))
                self._style({f"{p}/action/a_sub": A}, widths=0.75)
                rec.log(f"{p}/action/a_sub", rr.Scalars(data["a_sub"][j]))
                rec.log(f"{p}/neighbours/opt", rr.Scalars(opt))
                rec.log(f"{p}/neighbours/sub", rr.Scalars(sub))
                line += (f" a_opt=neighbour {opt} (d={data['distances'][j, opt]:.3f}, "
                         f"Q'={data['target_q'][j, opt]:.2f}), a_sub=neighbour {sub} "
                         f"(d={data['distances'][j, sub]:.3f}, Q'={data['target_q'][j, sub]:.2f})")
            lines.append(line)
        for line in lines:  # one row each: a view shows a multi-line row's first line only
            rec.log("probes/log", rr.TextLog(line))


_LOW_SPACE = 1 << 20  # bytes free below which a failed write is taken for a full disk


# A flush waits at most this long. Rerun 0.41's file sink can wait forever otherwise: when
# its writer thread dies on ENOSPC while a flush command is still queued behind the data it
# failed on, nothing ever answers that command (seen once in the test suite, stack in
# docs/bad-input.md). The timeout's RuntimeError goes through _WriteErrors like the writer's own.
FLUSH_TIMEOUT_S = 120.0


class _WriteErrors:
    """Turns the Rerun writer's failure on a full disk (`RuntimeError: File-writer thread
    shut down prematurely`, after the writer thread hit ENOSPC, or a flush that timed out
    behind it) into OSError(ENOSPC), which `ira.main` reports as a full disk (exit 4) like
    checkpoint and MCAP writes."""

    def __init__(self, sink: RerunSink):
        self.sink = sink

    def __enter__(self):
        return self

    def __exit__(self, kind, error, tb) -> bool:
        if kind is not None and issubclass(kind, RuntimeError):
            self.sink.rec = None  # the writer is gone: later calls must not touch it
            path = self.sink.path
            if disk_full(path):
                raise OSError(errno.ENOSPC, f"no space left on the disk holding {path}",
                              path) from error
        return False


def disk_full(path: str) -> bool:
    """Whether the file system holding `path` has (almost) no space left."""
    try:
        st = os.statvfs(os.path.dirname(os.path.abspath(path)))
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < _LOW_SPACE
