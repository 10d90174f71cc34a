r"""Retrieval and IRA updates on a real run's data, next to tools/bench.py's synthetic set.

  python bench/real_data.py runs/study/cheetah-run/ira/seed0 [--rounds 8]

Loads the run's checkpoint (networks, optimisers, replay buffer, explored-action buffer),
rebuilds the exact k-NN index over its explored actions and times, interleaved over
`--rounds` rounds, 1 torch thread:
- the k-NN search of pi(s) for 256 replay states (what an update does), with one action
  added to the buffer per search (index upkeep included), with the engine the run uses
  (KNNIndex's choice for its d) and with each native engine forced (bitmap, boxes), vs
  `torch.cdist(p=inf)` + topk; and both engines on the synthetic set's queries;
- a whole IRA update on the run's replay buffer, vs the same update (same update backend
  as the run) on tools/bench.py's synthetic data (random replay, n = 2e5 independently
  saturated actions).
Also prints how far the real queries are from their neighbours, and the index's work
counters per query (how many exact distance checks the search needed).
"""

import argparse
import json
import os
import statistics
import time

import torch
from ml_collections import config_dict

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from ira import configlib  # noqa: E402
from ira.agent import Agent  # noqa: E402
from ira.buffers import ActionBuffer, ReplayBuffer  # noqa: E402
from ira.loop import build_index  # noqa: E402
from ira.retrieval import KNNIndex  # noqa: E402
from tools import bench, bench_retrieval  # noqa: E402

B = 256


def load_run(workdir: str):
    with open(os.path.join(workdir, "config.json")) as f:
        config = config_dict.ConfigDict(configlib.with_added_keys(json.load(f)))
    state = torch.load(os.path.join(workdir, "checkpoint.pt"), weights_only=True)
    obs_dim, act_dim = state["replay"]["obs"].shape[1], state["action_buffer"]["data"].shape[1]
    replay = ReplayBuffer(config.agent.replay_size, obs_dim, act_dim, seed=0)
    replay.load_state_dict(state["replay"])
    buf = ActionBuffer(config.ira.buffer_size, act_dim)
    buf.load_state_dict(state["action_buffer"])
    index = build_index(config, buf, torch.device("cpu"))
    agent = Agent(config, obs_dim, act_dim, seed=0, action_buffer=buf, index=index)
    agent.load_state_dict(state["agent"])
    return config, agent, replay, buf, index, state["run"]["step"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("workdir", help="an IRA run directory with a checkpoint.pt")
    p.add_argument("--rounds", type=int, default=8)
    a = p.parse_args()
    torch.set_num_threads(1)
    config, agent, replay, buf, index, step = load_run(a.workdir)
    k = config.ira.k
    kind = "ira_native" if config.agent.backend == "native" else "ira"  # the run's backend
    synth, s_replay, s_buf, s_stream = bench.build(kind, replay.obs.shape[1], buf.act_dim)
    # Actions to add, one per search: the run's own, replayed (keeps the buffer realistic).
    stream = buf.actions[torch.randperm(buf.size, generator=torch.Generator().manual_seed(0))]

    def real_search(i, queries):
        buf.add(stream[i % stream.shape[0]])
        return index.search(queries, k)

    engines = {e: KNNIndex(buf, metric=index.metric, engine=e) for e in ("bitmap", "boxes")}
    # tools/bench.py's synthetic IRA case: an untrained actor's pi(s) on saturated actions
    s_engines = {e: KNNIndex(s_buf, engine=e) for e in ("bitmap", "boxes")}
    s_queries = [synth.actor(s_replay.sample(B).obs).detach() for _ in range(a.rounds)]
    times = {"search, real": [], "search, real, bitmap engine": [],
             "search, real, box engine": [], "search, synthetic, bitmap engine": [],
             "search, synthetic, box engine": [], "cdist, real": [], "update, real": [],
             "update, synthetic": []}
    queries = [agent.actor(replay.sample(B).obs).detach() for _ in range(a.rounds)]
    index.search_stats(reset=True)
    counter = 0
    for r in range(a.rounds + 1):  # round 0 is a warm-up
        q = queries[r % a.rounds]
        for name, other in zip(("bitmap", "box"), engines.values()):
            t = time.perf_counter()
            for _ in range(10):
                buf.add(stream[counter % stream.shape[0]])
                counter += 1
                other_res = other.search(q, k)
            times[f"search, real, {name} engine"].append((time.perf_counter() - t) / 10)
            assert torch.equal(other_res.slots, index.search(q, k).slots), name
        for name, other in zip(("bitmap", "box"), s_engines.values()):
            t = time.perf_counter()
            for i in range(10):
                s_buf.add(s_stream[(counter + i) % s_stream.shape[0]])
                other_res = other.search(s_queries[r % a.rounds], k)
            times[f"search, synthetic, {name} engine"].append((time.perf_counter() - t) / 10)
        t = time.perf_counter()
        for _ in range(10):
            res = real_search(counter, q)
            counter += 1
        times["search, real"].append((time.perf_counter() - t) / 10)
        t = time.perf_counter()
        ref = bench_retrieval.brute_force_cdist(buf.actions, q, k, float("inf"))
        times["cdist, real"].append(time.perf_counter() - t)
        assert torch.equal(res.distances, ref), "the index and brute force disagree"
        times["update, real"].append(bench.time_updates(agent, replay, buf, stream, 10,
                                                        counter))
        counter += 10
        times["update, synthetic"].append(bench.time_updates(synth, s_replay, s_buf, s_stream,
                                                             10, 10 * r))
        if r == 0:
            for v in times.values():
                v.clear()
            index.search_stats(reset=True)
    stats = index.search_stats()
    searches = 10 * a.rounds
    dist = index.search(queries[0], k).distances
    print(f"{a.workdir}: step {step:,}, explored actions n = {buf.size:,}, d = {buf.act_dim}, "
          f"k = {k}, 1 thread, {a.rounds} rounds")
    print(f"neighbour distances (L-inf) of pi(s): nearest median {dist[:, 0].median():.3f}, "
          f"k-th median {dist[:, -1].median():.3f}")
    print(f"engine {index.engine}; index work per query: "
          f"{stats['candidates'] / (searches * B):.0f} exact checks")
    med = {name: statistics.median(v) * 1e3 for name, v in times.items()}
    for name, ms in med.items():
        print(f"{name:20} {ms:8.2f} ms")
    ratio = {kind: med[f"search, {kind}, box engine"] / med[f"search, {kind}, bitmap engine"]
             for kind in ("real", "synthetic")}
    print(f"box / bitmap engine search time: real {ratio['real']:.2f}, "
          f"synthetic {ratio['synthetic']:.2f}")
    print(f"search speed-up over cdist: {med['cdist, real'] / med['search, real']:.0f}x; "
          f"real / synthetic update time: {med['update, real'] / med['update, synthetic']:.2f}")


if __name__ == "__main__":
    main()
