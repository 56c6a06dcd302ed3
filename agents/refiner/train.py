"""Train a grasp refiner by PPO against physics: one-step episodes through `mg_env.make_vec`.

    python -m agents.refiner.train --bases 'retrieval:{"checkpoint": "R"}' --dataset datasets/multigraspset_v1 \
        --leave-one-out --instructions-per-object 4 --hands allegro shadow panda --num-envs 3 \
        --minutes 60 --out outputs/refiner          # R: v1's retrieval agent, saved

One file, arguments at the top (CleanRL style). Each env process holds a `RefineEnv` of one hand
(env i: hands[i % len(hands)]) that picks one of the base agents per episode. An episode
is one grasp: the base agent proposes from the observation, the policy samples a residual, the env
judges the refined grasp. With one step there is nothing to bootstrap: the advantage is
reward - V(features). Training objects: the library's TRAIN split, minus the objects the base
agents were fitted on (their proposals there would be copies of training grasps, not the
transfers they make at test time), `n_objects` of them spread over the categories; each episode
asks one of the object's own train-split requests, so the proposals are the instruction-conditioned
ones of test time. The val and test splits are never read.

Writes OUT/policy.pt (the refiner), OUT/config.json (every hyper-parameter, data, time),
OUT/train_log.csv (one row per update), OUT/curve.png and OUT/state.pt (optimiser, step, RNG:
what `--resume` continues from). Progress bar: success rate and env-steps/s.
"""
from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from mg_env.cache import atomic_write_json
from mg_env.cli import (UsageError, about, arg, float_in, int_at_least, make_folder, parser_from_dataclass,
                        positive_float, run)

from ..base import Agent, agent_class, make_agent
from ..samples import load_samples
from .env import REWARD, RefineEnv, RewardWeights
from .features import hand_index, parse_bounds, residual_bounds
from .policy import RefinerPolicy


ROLLOUTS = ("workers", "lockstep", "overlap")  # Args.rollout


@dataclass
class Args:
    out: str = arg("runs/refiner", "output folder (policy, config, log, curve, resumable state)")
    dataset: str = arg("datasets/multigraspset_v0h", "the base agents' data (retrieval's index, the cvae's "
                       "training set) and the source of each object's train-split requests")
    bases: list[str] = arg(["retrieval"], "base agents, one picked at random per episode: NAME or NAME:{json "
                           "options}, e.g. 'reference:{\"shift\": 0.02, \"axis\": 1}' (the tests' spoiled agent); "
                           "retrieval and cvae are deterministic given the object, so their proposals are cached "
                           "per object")
    cvae_checkpoint: str = arg("", "folder of a trained cvae, when 'cvae' is a base")
    hands: list[str] = arg(["allegro", "shadow", "panda"], "hands trained (env i: hands[i %% len(hands)])")
    objects: list[str] = arg([], "train on these objects instead (tests: one primitive)")
    n_objects: int = arg(264, "train objects (at most the 260 of the 13 categories; the 4 primitives are not "
                              "drawn: choose_objects' round robin). Loading one costs ~10 ms per process once its "
                              "CoACD hulls are on disk (the first computation, 2-30 s, happens once per machine)",
                         type=int_at_least(1))
    instructions_per_object: int = arg(8, "each episode asks one of up to this many of the object's train requests "
                                          "(for the episode's hand), as the evaluation asks: ~2 K distinct proposals "
                                          "per hand, each proposed once (~40 ms). 0: the empty instruction (one "
                                          "proposal per object and hand, as refiner_v0h and refiner_v1 were trained: "
                                          "refiner_v1 memorised its 64 proposals per hand, docs/refiner.md)",
                                       type=int_at_least(0))
    bounds: list[str] = arg([], "HAND.FIELD=VALUE overrides of features.RESIDUAL, e.g. panda.position=0.06 "
                                "(stored with the checkpoint; the refined agent applies the same scale)")
    leave_one_out: bool = arg(False, "retrieval never proposes an object's own grasps, so the refiner can train "
                                     "on objects of retrieval's index (v1 holds every train object: none is left "
                                     "to exclude)")
    seed: int = arg(0, "torch, object choice, requests, env resets", type=int_at_least(0))
    # --- PPO (CleanRL's continuous-action defaults unless said) -------------------------------------
    init_std: float = arg(0.1, "exploration std of the residual's pre-tanh u at the start (policy.INIT_STD's "
                               "reason)", type=positive_float)
    num_envs: int = arg(3, "env processes; one per hand by default (2 cores: a third process fills the gaps)",
                        type=int_at_least(1))
    rollout: str = arg("workers", "workers: each env process runs its episodes with a copy of the policy and the "
                                  "processes meet once per update (bench/refiner.py: the faster); lockstep: one "
                                  "vector step per grasp, every process waits for the slowest trial of the step "
                                  "(heavy-tailed: 5-100 ms); overlap: workers, with the PPO update running while "
                                  "the processes collect the next batch (`Overlapped`: that batch is sampled one "
                                  "update behind)", choices=ROLLOUTS)
    num_steps: int = arg(32, "grasps per env per update: 96 samples per update with 3 envs", type=int_at_least(1))
    update_epochs: int = arg(4, "PPO epochs per update", type=int_at_least(1))
    num_minibatches: int = arg(4, "minibatches per PPO epoch", type=int_at_least(1))
    lr: float = arg(3e-4, "Adam's rate", type=positive_float)
    clip_coef: float = arg(0.2, "PPO's ratio clip", type=positive_float)
    vf_coef: float = arg(0.5, "value loss weight", type=float_in(0.0))
    ent_coef: float = arg(0.0, "entropy bonus: the Gaussian's std is learned; no bonus needed for a bandit of "
                               "this size", type=float_in(0.0))
    max_grad_norm: float = arg(0.5, "gradient norm clip", type=positive_float)
    target_kl: float = arg(0.05, "stop an update's epochs early beyond this KL (small batches are noisy)",
                           type=positive_float)
    # --- reward (env.RewardWeights; --contact 0 --fit 0 --proposal 0 is success only) ---------------
    contact: float = arg(REWARD.contact, "weight of the touching fingers' share (env.RewardWeights)",
                         type=float_in(0.0))
    fit: float = arg(REWARD.fit, "weight of the fit cost to the observed cloud (env.RewardWeights)",
                     type=float_in(0.0))
    penetration: float = arg(REWARD.penetration, "weight per cm of initial penetration (env.RewardWeights)",
                             type=float_in(0.0))
    proposal: float = arg(REWARD.proposal, "weight of the residual's size (env.RewardWeights)", type=float_in(0.0))
    # --- budget ---------------------------------------------------------------------------------
    minutes: float = arg(60.0, "wall clock of the training loop (the issue's budget on this 2-core CPU)",
                         type=positive_float)
    total_steps: int = arg(1_000_000, "env steps, upper bound (minutes usually ends first)", type=int_at_least(1))
    checkpoint_every: int = arg(10, "updates between checkpoints", type=int_at_least(1))
    resume: bool = arg(False, "continue from OUT/state.pt (else an old train_log.csv there is replaced)")
    threads: int = arg(1, "torch threads of the learner (the env processes use the cores)", type=int_at_least(1))


def parse_args(argv: list[str] | None = None) -> Args:
    return Args(**vars(parser_from_dataclass(Args, description=__doc__).parse_args(argv)))


# --- the environments -------------------------------------------------------------------------
def parse_base(spec: str) -> tuple[str, dict]:
    """NAME or NAME:{json options} -> (NAME, options)."""
    name, _, opts = spec.partition(":")
    try:
        kwargs = json.loads(opts) if opts else {}
    except json.JSONDecodeError as e:
        raise ValueError(f"base {spec!r}: the options after ':' are not valid JSON "
                         f"({e.msg} at column {e.colno})") from None
    if not isinstance(kwargs, dict):
        raise ValueError(f"base {spec!r}: the options after ':' must be a JSON object, "
                         "e.g. 'reference:{\"shift\": 0.02}'")
    return name, kwargs


def check_args(args: Args) -> None:
    """What the env processes would otherwise find out one by one, each with its own traceback."""
    from mg_env.datasets import load_dataset
    from mg_env.objects import list_objects

    with about("--hands"):
        for h in args.hands:
            hand_index(h)
    with about("--bases"):
        names = [parse_base(b)[0] for b in args.bases]
        for name in names:
            agent_class(name)
    if "cvae" in names and not args.cvae_checkpoint:
        raise UsageError("--bases cvae needs --cvae-checkpoint FOLDER (python -m agents.train_cvae)")
    with about("--bounds"):
        parse_bounds(args.bounds)
    unknown = sorted(set(args.objects) - set(list_objects()))
    if unknown:
        raise UsageError(f"--objects: unknown object(s) {unknown[:5]}; see mg_env.objects.list_objects()")
    with about("--dataset"):
        load_dataset(args.dataset)


def make_base(spec: str, args: Args) -> Agent:
    """A base agent from NAME or NAME:{json options}; retrieval reads --dataset, cvae --cvae-checkpoint."""
    name, kwargs = parse_base(spec)
    if name == "retrieval":  # its index: --dataset unless the spec names one ('retrieval:{"dataset": "D"}')
        return make_agent("retrieval", **{"dataset": args.dataset, "leave_out_query": args.leave_one_out, **kwargs})
    if name == "cvae":
        if not args.cvae_checkpoint:
            raise ValueError("base 'cvae' needs --cvae-checkpoint FOLDER (python -m agents.train_cvae)")
        return make_agent("cvae", checkpoint=args.cvae_checkpoint, **{"z_scale": 0.0, **kwargs})
    return make_agent(name, **kwargs)


def train_objects(args: Args) -> list[str]:
    """`n_objects` TRAIN-split library objects the bases were not fitted on (with `leave_one_out`: any),
    round robin over categories."""
    if args.objects:
        return list(args.objects)
    from dataset_tools.build import choose_objects
    from mg_env.datasets import load_dataset
    from mg_env.objects import list_objects, split_of

    fitted = set() if args.leave_one_out else {r.object_id for r in load_dataset(args.dataset).grasps}
    pool = [o for o in choose_objects(len(list_objects()), args.seed, build_order=True)
            if split_of(o) == "train" and o not in fitted]
    return sorted(pool[: args.n_objects])


BATCH_KEYS = ("points", "state", "u", "logp", "value", "reward")  # one PPO sample: what both collectors store


class RefineWrapper:
    """Picklable `make_vec` wrapper: env -> Collector(RefineEnv) with the bases built inside the worker."""

    def __init__(self, args: Args):
        self.args = args

    def __call__(self, env):
        torch.set_num_threads(1)
        a = self.args
        weights = RewardWeights(contact=a.contact, fit=a.fit, penetration=a.penetration, proposal=a.proposal)
        hand = env.unwrapped.spec_hand.name
        asks = train_instructions(a, hand, env.unwrapped.objects)
        bounds = residual_bounds(parse_bounds(a.bounds))[hand]
        # the bases are deterministic given (object, instruction): retrieval, the cvae at its z_scale 0
        return Collector(RefineEnv(env, [make_base(b, a) for b in a.bases], reward=weights, bounds=bounds,
                                   deterministic=True, instructions=asks))


def train_instructions(args: Args, hand: str, objects: list[str]) -> dict[str, list[str]] | None:
    """object -> up to `instructions_per_object` distinct train-split requests of `hand` on it (a seeded
    choice), or None (the empty instruction) when instructions_per_object is 0."""
    if args.instructions_per_object <= 0:
        return None
    mine = {}
    for s in load_samples(args.dataset, "train", hands=[hand]):
        if s.object_id in objects:
            mine.setdefault(s.object_id, set()).add(s.instruction)
    rng = np.random.default_rng(args.seed)
    out = {}
    for o in sorted(mine):
        asks = sorted(mine[o])
        keep = rng.choice(len(asks), size=min(args.instructions_per_object, len(asks)), replace=False)
        out[o] = [asks[i] for i in sorted(keep)]
    return out


class Collector(gym.Wrapper):
    """Runs whole one-step episodes inside its env process with a local copy of the policy
    (`envs.call("collect", ...)`): the learner sends the weights once per update instead of an
    action per grasp, so the processes wait for one another once per batch, not after every trial.
    Transparent otherwise (reset/step pass through)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.policy = RefinerPolicy()
        self.obs = None
        self.rank = 0  # which process of the vector env (`envs.set_attr("rank", ...)`): its noise seed

    def reset(self, **kwargs):
        self.obs, info = self.env.reset(**kwargs)
        return self.obs, info

    def step(self, action):
        out = self.env.step(action)
        self.obs = None  # a finished episode: the next collect starts with a reset
        return out

    def collect(self, n: int, weights: dict, seed: int) -> dict:
        """n episodes with `weights`, exploration noise seeded by (seed, rank): arrays as `collect` batches them."""
        torch.manual_seed(seed + self.rank)
        self.policy.load_state_dict(weights)
        buf, results = {k: [] for k in BATCH_KEYS}, []
        for _ in range(n):
            if self.obs is None:
                self.reset()
            points, state = to_tensors({k: v[None] for k, v in self.obs.items()})
            with torch.no_grad():
                dist, value = self.policy.distribution(points, state)
                u = dist.sample()
            _, reward, _, _, info = self.step(torch.tanh(u)[0].numpy())
            for k, v in zip(BATCH_KEYS, (points, state, u, log_prob(dist, u), value, torch.tensor([reward], dtype=torch.float32))):
                buf[k].append(v)
            results.append({"hand": info["hand"], "proposer": info["proposer"], "success": bool(info["success"]),
                            "reward": float(reward), "step_s": float(self.env.unwrapped.last_wall_time)})
        return {"batch": {k: torch.cat(v) for k, v in buf.items()}, "results": results}


def make_envs(args: Args, objects: list[str]):
    import mg_env

    ids = [mg_env.env_id(h) for h in args.hands]
    envs = mg_env.make_vec(ids, num_envs=args.num_envs, wrappers=[RefineWrapper(args)], objects=objects, metrics=None)
    envs.set_attr("rank", list(range(args.num_envs)))  # each Collector's noise seed
    return envs


# --- PPO ----------------------------------------------------------------------------------------
def log_prob(dist, u):
    return dist.log_prob(u).sum(1)


def ppo_update(policy, opt, batch: dict, args: Args) -> dict:
    n = len(batch["reward"])
    adv = batch["reward"] - batch["value"]
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    mb = max(1, n // args.num_minibatches)
    stats = {"approx_kl": 0.0, "clipfrac": 0.0, "v_loss": 0.0, "pg_loss": 0.0}
    for epoch in range(args.update_epochs):
        perm = torch.randperm(n)
        kls = []
        for start in range(0, n, mb):
            i = perm[start:start + mb]
            dist, value = policy.distribution(batch["points"][i], batch["state"][i])
            new_lp = log_prob(dist, batch["u"][i])
            ratio = (new_lp - batch["logp"][i]).exp()
            pg = torch.max(-adv[i] * ratio, -adv[i] * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
            v_loss = 0.5 * ((value - batch["reward"][i]) ** 2).mean()
            entropy = dist.entropy().sum(1).mean()
            loss = pg + args.vf_coef * v_loss - args.ent_coef * entropy
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), args.max_grad_norm)
            opt.step()
            with torch.no_grad():
                kls.append(float(((ratio - 1) - (new_lp - batch["logp"][i])).mean()))
                stats["clipfrac"] = float(((ratio - 1).abs() > args.clip_coef).float().mean())
            stats.update(v_loss=v_loss.item(), pg_loss=pg.item())
        stats["approx_kl"] = float(np.mean(kls))
        if stats["approx_kl"] > args.target_kl:
            break
    return stats


def to_tensors(obs: dict) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.as_tensor(obs["points"], dtype=torch.float32), torch.as_tensor(obs["state"], dtype=torch.float32)


def collect_in_workers(envs, policy, args: Args, update: int):
    """num_steps episodes in each env process (`Collector.collect`), with the current weights; returns
    (batch, per-grasp results). Each process's noise is seeded by (seed, update, process)."""
    return gather(envs.call("collect", *collect_call(policy, args, update)), args)


def collect_call(policy, args: Args, update: int) -> tuple:
    """The arguments of `Collector.collect` for `update`: episodes per process, weights, noise seed."""
    weights = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    return args.num_steps, weights, args.seed * 1_000_003 + update * 1009


def gather(parts: list[dict], args: Args):
    batch = {k: torch.cat([p["batch"][k] for p in parts]) for k in parts[0]["batch"]}
    results = [{**r, "base": args.bases[r.pop("proposer")]} for p in parts for r in p["results"]]
    return batch, results


class Overlapped:
    """`--rollout overlap`: the workers mode with the learner's PPO update running while the processes
    collect the next batch (gymnasium's call_async / call_wait), instead of the processes waiting for it.
    The next batch is therefore sampled with the weights from before the update on this one, one update
    behind. PPO's ratio is taken against the log-probs stored at sampling time (the weights that sampled),
    so the clipped objective is still the right surrogate for that batch: the batch is one update older."""

    def __init__(self, envs, args: Args):
        self.envs, self.args, self.pending = envs, args, False

    def __call__(self, policy, update: int):
        if not self.pending:
            self._start(policy, update)
        parts = self.envs.call_wait()
        self._start(policy, update + 1)  # the processes go on while the caller updates on `parts`
        return gather(parts, self.args)

    def _start(self, policy, update: int) -> None:
        self.envs.call_async("collect", *collect_call(policy, self.args, update))
        self.pending = True

    def drain(self) -> None:
        """Wait for the batch in flight (discarded), so the processes can be closed."""
        if self.pending:
            self.envs.call_wait()
            self.pending = False


def collect_batch(envs, policy, obs, args: Args, update: int, overlapped: Overlapped):
    """One update's batch in `args.rollout` mode: (batch, next obs, per-grasp results). The workers modes
    leave `obs` as it is (each process keeps its own)."""
    if args.rollout == "lockstep":
        return collect(envs, policy, obs, args)
    if args.rollout == "overlap":
        batch, results = overlapped(policy, update)
    else:
        batch, results = collect_in_workers(envs, policy, args, update)
    return batch, obs, results


def collect(envs, policy, obs, args: Args):
    """num_steps vector steps with the stochastic policy; returns (batch, next obs, per-grasp results)."""
    buf = {k: [] for k in BATCH_KEYS}
    results = []
    for _ in range(args.num_steps):
        points, state = to_tensors(obs)
        with torch.no_grad():
            dist, value = policy.distribution(points, state)
            u = dist.sample()
            logp = log_prob(dist, u)
        action = torch.tanh(u).numpy()
        obs_next, reward, _, _, info = envs.step(action)
        final = info["final_info"]
        for e in range(args.num_envs):
            results.append({"hand": final["hand"][e], "base": args.bases[int(final["proposer"][e])],
                            "success": bool(final["success"][e]), "reward": float(reward[e])})
        for k, v in zip(BATCH_KEYS, (points, state, u, logp, value, torch.as_tensor(reward, dtype=torch.float32))):
            buf[k].append(v)
        obs = obs_next
    return {k: torch.cat(v) for k, v in buf.items()}, obs, results


# --- saving -------------------------------------------------------------------------------------
def save(out: Path, policy, opt, step: int, update: int, elapsed: float, config: dict) -> None:
    tmp = out / "state.pt.tmp"
    torch.save({"policy": policy.state_dict(), "opt": opt.state_dict(), "step": step, "update": update,
                "elapsed": elapsed, "torch_rng": torch.get_rng_state()}, tmp)
    os.replace(tmp, out / "state.pt")
    tmp = out / "policy.pt.tmp"
    torch.save(policy.state_dict(), tmp)
    os.replace(tmp, out / "policy.pt")
    atomic_write_json(out / "config.json", {**config, "env_steps": step, "updates": update, "train_minutes": elapsed / 60})


def upgrade_log(path: Path, fields: list[str]) -> None:
    """A log written by an older train.py (other columns) is rewritten with `fields` before `--resume`
    appends to it: its rows keep their values, new columns stay empty."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames == fields:
            return
        rows = list(reader)
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def plot_curve(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(out / "train_log.csv")))
    if not rows:
        return
    steps = np.array([float(r["env_steps"]) for r in rows])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in [k for k in rows[0] if k.startswith("success_")]:
        y = np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])
        w = min(50, len(y))  # moving average over 50 updates: ~1,600 grasps per hand, +-0.7 points at 8 %
        smooth = np.convolve(np.nan_to_num(y), np.ones(w) / w, mode="valid")
        ax.plot(steps[w - 1:], smooth, label=key.removeprefix("success_"))
    ax.set_xlabel("env steps (grasps judged)")
    ax.set_ylabel("success (stochastic policy, train objects)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    args = parse_args(argv)
    check_args(args)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    out = make_folder(args.out)
    objects = train_objects(args)
    policy = RefinerPolicy(init_std=args.init_std)
    opt = torch.optim.Adam(policy.parameters(), lr=args.lr, eps=1e-5)
    step, update, elapsed = 0, 0, 0.0
    if args.resume and (out / "state.pt").exists():
        st = torch.load(out / "state.pt", weights_only=False)
        policy.load_state_dict(st["policy"])
        opt.load_state_dict(st["opt"])
        step, update, elapsed = st["step"], st["update"], st["elapsed"]
        torch.set_rng_state(st["torch_rng"])
    elif (out / "train_log.csv").exists():
        (out / "train_log.csv").unlink()
    config = {"args": asdict(args), "bounds_overrides": parse_bounds(args.bounds), "objects": objects, "policy_parameters": sum(p.numel() for p in policy.parameters())}
    envs = make_envs(args, objects)
    obs, _ = envs.reset(seed=args.seed + 1000 * update)
    overlapped = Overlapped(envs, args)
    fields = ["update", "env_steps", "minutes", "env_steps_per_s", "env_step_median_ms", "reward", "success",
              *[f"success_{h}" for h in args.hands], *[f"success_{b.partition(':')[0]}" for b in args.bases], "approx_kl", "clipfrac", "v_loss", "pg_loss", "std"]
    upgrade_log(out / "train_log.csv", fields)
    log = open(out / "train_log.csv", "a", newline="")
    writer = csv.DictWriter(log, fieldnames=fields)
    if log.tell() == 0:
        writer.writeheader()
    bar = tqdm(total=int(args.minutes * 60), initial=int(elapsed), unit="s", desc="refiner PPO")
    t_start = time.time() - elapsed
    while time.time() - t_start < args.minutes * 60 and step < args.total_steps:
        t0 = time.time()
        batch, obs, results = collect_batch(envs, policy, obs, args, update, overlapped)
        sps = len(results) / (time.time() - t0)
        stats = ppo_update(policy, opt, batch, args)
        step += len(results)
        update += 1
        row = {"update": update, "env_steps": step, "minutes": round((time.time() - t_start) / 60, 3),
               "env_steps_per_s": round(sps, 2), "reward": float(np.mean([r["reward"] for r in results])),
               # the median env.step of this batch's own trials (workers mode): the target's reference
               "env_step_median_ms": round(1000 * float(np.median([r["step_s"] for r in results])), 1) if "step_s" in results[0] else "",
               "success": float(np.mean([r["success"] for r in results])),
               "std": float(policy.log_std.detach().exp().mean()), **{k: round(v, 5) for k, v in stats.items()}}
        for key, group in [("hand", h) for h in args.hands] + [("base", b) for b in args.bases]:
            s = [r["success"] for r in results if r[key] == group]
            row[f"success_{group.partition(':')[0]}"] = float(np.mean(s)) if s else ""
        writer.writerow(row)
        log.flush()
        bar.update(int(time.time() - t_start - bar.n))
        bar.set_postfix(success=f"{row['success']:.2f}", sps=f"{sps:.1f}", steps=step)
        if update % args.checkpoint_every == 0:
            save(out, policy, opt, step, update, time.time() - t_start, config)
            plot_curve(out)
    bar.close()
    overlapped.drain()
    envs.close()
    save(out, policy, opt, step, update, time.time() - t_start, config)
    plot_curve(out)
    print(json.dumps({"env_steps": step, "updates": update, "minutes": (time.time() - t_start) / 60}))
    return 0


def cli() -> None:
    """Console entry point `mg-train-refiner`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
