r"""Evaluates a saved policy: deterministic episodes on fresh seeds, a video, an exported actor.

  python tools/evaluate.py runs/cheetah-run/ira/seed0                  # 10 episodes, seed 100
  python tools/evaluate.py runs/cheetah-run/ira/seed0 --episodes 20 --seed 7 --video out.mp4
  python tools/evaluate.py runs/.../checkpoint.prev.pt --mcap eval-mcap/ --export actor.pt

RUN_OR_CHECKPOINT is a run directory (its checkpoint.pt) or a checkpoint file. The learner
is rebuilt from the config the checkpoint holds (the run's resolved config.json), for every
algorithm and both suites (env.suite dmc or gym), and acts as in the run's evaluations: the
deterministic policy (TD3 family: pi(s); SAC, MBPO: tanh of the mean; PPO: the mean on the
normalised observation; ALH: with its evaluation hypothesis). The episodes are consecutive
resets of one environment seeded with --seed (the run's own evaluations used seed + 10000,
its training seed). Prints the mean +- std (np.std) and every episode's return.

--video writes the first episode, one frame every --stride policy steps at real time, as
MP4 (or GIF by the name's extension), through MuJoCo's off-screen renderer (docs/setup.md,
"Off-screen rendering"); --mcap DIR writes every episode as an MCAP file
(`tools/replay_mcap.py` reads them); --export writes the deterministic policy as TorchScript
(obs [B, O] float32 -> action [B, A] in [-1, 1]; not for ALH, whose action depends on a
hypothesis built from the episode so far), checked against the learner's own actions.
A missing, corrupt or foreign file is a one-line error with exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import types

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from ira import checkpoint as ckpt  # noqa: E402
from ira import configlib  # noqa: E402
from ira.rendering import RenderingUnavailableError  # noqa: E402

MAX_SEED = 2**32 - 1


class ToolError(Exception):
    """Bad input: printed as one line, exit status 2."""


def load(path: str) -> tuple[dict, str]:
    """(checkpoint state, the file it came from) for a run directory or a checkpoint file."""
    if os.path.isdir(path):
        if not ckpt.exists(path):
            raise ToolError(f"{path} holds no {ckpt.NAME}: pass a run directory with a "
                            "checkpoint, or a checkpoint file")
        return ckpt.load(path), ckpt.path_in(path)
    if os.path.isfile(path):
        return ckpt.load_file(path), path
    raise ToolError(f"{path}: no such file or directory")


def config_of(state: dict):
    """The run's resolved config, as a ConfigDict, set up for acting only: the PyTorch
    update in fp32 (acting is the same numpy path on either; nothing is compiled or
    checked for bf16) and a small replay buffer (none of it is in the learner's state)."""
    from ml_collections import config_dict

    try:
        raw = configlib.with_added_keys(json.loads(state["config"]))
    except (TypeError, ValueError) as e:
        raise ToolError(f"the checkpoint's config is unreadable ({e}): pass a checkpoint "
                        "written by ira.main") from None
    config = config_dict.ConfigDict(raw)
    config.agent.backend, config.agent.precision = "torch", "fp32"
    config.agent.replay_size = min(config.agent.replay_size, 1024)
    return config


def build_agent(config, state: dict, device):
    """The learner of the run's algorithm with the checkpoint's weights (and, for PPO, its
    observation statistics; for ALH its hypothesis state)."""
    from ira.logger import Logger
    from ira.loop import trainer_class

    trainer = trainer_class(config)(config, ROOT, 0, device, Logger([]))
    try:
        trainer.agent.load_state_dict(state["agent"])
    except (KeyError, ValueError, RuntimeError, TypeError) as e:
        detail = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ToolError(f"the checkpoint's learner does not match its config ({detail}): "
                        "pass a checkpoint written by ira.main") from None
    finally:
        trainer.close()
    return trainer.agent


def policy_module(agent, config):
    """The deterministic policy as a torch module obs [B, O] -> action [B, A], or None."""
    import torch
    from torch import nn

    learner = configlib.spec_of(config).learner
    if learner == "alh":
        return None
    if learner == "ppo":
        from ira.ppo import NORM_EPS

        class PPOPolicy(nn.Module):
            """clip(mean(clip((obs - m) / sqrt(v + eps), +-c)), +-1): [B, O] -> [B, A]."""

            def __init__(self):
                super().__init__()
                self.mean_net = agent.net.mean
                on = agent.normalize_obs
                loc = torch.as_tensor(agent.obs_rms.mean if on else 0.0, dtype=torch.float64)
                var = torch.as_tensor(agent.obs_rms.var if on else 1.0 - NORM_EPS,
                                      dtype=torch.float64)
                self.register_buffer("loc", loc)
                self.register_buffer("scale", torch.sqrt(var + NORM_EPS))
                self.clip = float(agent.obs_clip) if on else float("inf")

            def forward(self, obs: torch.Tensor) -> torch.Tensor:
                z = ((obs.double() - self.loc) / self.scale).clamp(-self.clip, self.clip)
                return self.mean_net(z.float()).clamp(-1.0, 1.0)

        return PPOPolicy()
    return agent.actor  # Actor: pi(s); SquashedGaussianActor.forward: tanh(mean)


def export(agent, config, path: str, obs: np.ndarray) -> float:
    """Writes the TorchScript policy to `path`; returns its largest difference from the
    learner's own actions on the observations obs [N, O]."""
    import torch

    module = policy_module(agent, config)
    if module is None:
        raise ToolError("--export: ALH's action depends on a hypothesis built from the "
                        "episode so far, so it has no stand-alone actor to export")
    module = module.cpu().eval()
    example = torch.as_tensor(obs[:1], dtype=torch.float32)
    with torch.no_grad():
        traced = torch.jit.trace(module, example)
    tmp = path + ".tmp"
    traced.save(tmp)
    os.replace(tmp, path)
    loaded = torch.jit.load(path)
    with torch.no_grad():
        got = loaded(torch.as_tensor(obs, dtype=torch.float32)).numpy()
    want = np.stack([agent.act(o) for o in obs])
    return float(np.max(np.abs(got - want)))


def video_fn(config, stride: int, episode_steps: int | None):
    """A render(env, t) for `evaluate` that renders the first episode only."""
    from ira.sinks import settings as sink_settings
    from ira.sinks.render import FrameSchedule

    render = dataclasses.replace(sink_settings.read(config).render, stride=stride,
                                 max_frames=10**9)
    frame = FrameSchedule(render).render_fn(episode_steps)
    episodes = [0]

    def fn(env, t: int):
        if t == 0:
            episodes[0] += 1
        return frame(env, t) if episodes[0] == 1 else None

    return fn


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].strip(),
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("path", metavar="RUN_OR_CHECKPOINT",
                   help="run directory, or a checkpoint file (checkpoint.pt, checkpoint.prev.pt)")
    p.add_argument("--episodes", type=int, default=10, help="episodes (default 10)")
    p.add_argument("--seed", type=int, default=100, help="seed of the evaluation "
                   "environment (default 100)")
    p.add_argument("--video", default=None, help="write the first episode to this .mp4 or .gif")
    p.add_argument("--stride", type=int, default=1,
                   help="policy steps between two video frames (default 1: every step)")
    p.add_argument("--mcap", default=None, metavar="DIR",
                   help="write every episode as eval-<step>-<i>.mcap into DIR")
    p.add_argument("--export", default=None, metavar="FILE.pt",
                   help="write the deterministic policy as TorchScript")
    p.add_argument("--json", default=None, metavar="FILE",
                   help="also write the returns, lengths, mean and std to this JSON file")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    args = p.parse_args(argv)
    try:
        return run(args)
    except (ToolError, ckpt.CheckpointError, configlib.ConfigError,
            RenderingUnavailableError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def run(args) -> int:
    if args.episodes < 1:
        raise ToolError(f"--episodes={args.episodes}: give at least 1")
    if args.stride < 1:
        raise ToolError(f"--stride={args.stride}: give at least 1")
    if not 0 <= args.seed <= MAX_SEED:
        raise ToolError(f"--seed={args.seed}: give a seed in 0..{MAX_SEED} (dm_control's and "
                        "numpy's seeds are unsigned 32-bit)")
    if args.video and os.path.splitext(args.video)[1].lower() not in (".mp4", ".gif"):
        raise ToolError(f"--video={args.video}: give a .mp4 or .gif file name")
    for name, out in (("--video", args.video), ("--export", args.export),
                      ("--json", args.json)):
        if out and not os.path.isdir(os.path.dirname(os.path.abspath(out))):
            raise ToolError(f"{name}={out}: no directory {os.path.dirname(os.path.abspath(out))}")
    state, source = load(args.path)
    config = config_of(state)
    if args.video:
        from ira.sinks.render import ensure_backend  # before dm_control is imported

        ensure_backend()
    else:
        os.environ.setdefault("MUJOCO_GL", "disable")
    import torch

    from ira import envs
    from ira.evaluation import evaluate

    torch.set_num_threads(1)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ToolError("--device=cuda but CUDA is not available: pass --device=cpu")
    device = torch.device(args.device)
    agent = build_agent(config, state, device)
    env = envs.make(config.env, args.seed)
    sink = context = None
    if args.mcap:
        from ira.sinks import run_metadata
        from ira.sinks.mcap_sink import McapSink

        context = types.SimpleNamespace(control_timestep=env.control_timestep, scene=None)
        meta = run_metadata(config, args.seed, os.path.dirname(os.path.abspath(source)))
        meta["checkpoint"] = os.path.abspath(source)
        sink = McapSink(ROOT, 65_536, "zstd", 80, context=context, run_metadata=meta,
                        directory=args.mcap)
    render = video_fn(config, args.stride, env.episode_steps) if args.video else None
    record = args.episodes if args.mcap else (1 if args.video else 0)
    run_state = state["run"]
    result = evaluate(agent, env, args.episodes, config.agent.discount, record=record,
                      render=render)
    if sink is not None:
        from ira.logger import Clock

        clock = Clock(int(run_state["step"]), int(run_state["frame"]), agent.num_updates)
        for r in result.records:
            sink.episode(clock, r)
    c = config
    print(f"{source}: {c.algorithm} on {c.env.suite} {c.env.domain}-{c.env.task}, trained "
          f"{run_state['step']} steps ({run_state['frame']} frames); {args.episodes} "
          f"deterministic episodes from seed {args.seed}")
    print(f"return {result.mean:.1f} +- {result.std:.1f} (min {min(result.returns):.1f}, max "
          f"{max(result.returns):.1f}; mean length {np.mean(result.lengths):.0f} steps)")
    print("episodes: " + ", ".join(f"{r:.1f}" for r in result.returns))
    if args.json:
        out = {"checkpoint": os.path.abspath(source), "seed": args.seed,
               "step": int(run_state["step"]), "frame": int(run_state["frame"]),
               "returns": result.returns, "lengths": result.lengths, "mean": result.mean,
               "std": result.std}
        with open(args.json + ".tmp", "w") as f:
            json.dump(out, f, indent=2)
        os.replace(args.json + ".tmp", args.json)
    if args.mcap:
        print(f"wrote {len(result.records)} MCAP file(s) to {args.mcap}")
    if args.video:
        from ira.sinks import video

        images = result.records[0].images
        frames = [img for _, img in images]
        fps = video.episode_fps([t for t, _ in images], env.action_repeat,
                                env.control_timestep)
        write = video.write_gif if args.video.lower().endswith(".gif") else video.write_mp4
        write(args.video, frames, fps)
        print(f"wrote {len(frames)} frames of episode 1 at {fps:.1f} fps to {args.video}")
    if args.export:
        obs = np.concatenate([r.obs for r in result.records]) if result.records else None
        if obs is None:
            obs = np.stack([env.reset() for _ in range(8)])
        diff = export(agent, config, args.export, obs.astype(np.float32))
        print(f"wrote the policy as TorchScript to {args.export} (obs [B, {obs.shape[1]}] -> "
              f"action [B, {env.act_dim}]; largest difference from the learner's actions on "
              f"{len(obs)} observations: {diff:.2g})")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
