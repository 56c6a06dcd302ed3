"""The one interface every grasp generator implements, and the registry that builds them by name.

An agent reads exactly what the env returns (`points`, `normals`, `scale`, `hand`, `object`,
`instruction`) and proposes ONE `Grasp` for the env's hand; `env.step(grasp)` judges it. The env's
`hand` observation is an index into `mg_env.HANDS`; `hand_of(obs)` turns it into a name.

    agent = make_agent("random", seed=0)
    grasp = agent.act(obs)
    grasps = agent.act_batch([obs1, obs2])

New agents subclass `Agent` and register themselves with `@register_agent("name")`; their
constructor's keyword arguments are their documented options (`--agent NAME --agent-arg k=v`).
"""
from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Callable

import numpy as np

from mg_env.grasp import Grasp
from mg_env.hands import HANDS, get_hand

AGENTS: dict[str, type["Agent"]] = {}
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
# The one current checkpoint of each learned agent, loaded when no checkpoint is given. Its data, recipe
# and scores (and where it hurts): agents/checkpoints/README.md.
DEFAULT_CHECKPOINTS: dict[str, str] = {
    "graspllm": "graspllm_context_v3",  # Multi-GraspLLM with a retrieved context, CPU recipe on v3: its best row,
    #                                     which is retrieval's (it keeps the transfer); the paper's: graspllm_cpu_mix_v1
    "cvae": "cvae_v0h",                 # the CVAE baseline trained on v0h
    "diffusion": "diffusion_v1",        # the diffusion baseline (SceneDiffuser-style) trained on v1
    "refined": "refiner_v3",            # the PPO refiner for a v0h-retrieval base (+11.9 points there)
    "ranked": "ranker_v4",              # the hold classifier over retrieval's transfers, labels with a margin; chosen on v3 val
    "chosen": "chooser_v3",             # retrieval's transfers, picked by a chooser that reads the instruction (agents.chooser)
}
# Where each built-in agent lives, imported on first use so that `make_agent` stays cheap.
BUILTIN_MODULES: dict[str, str] = {
    "random": ".random_agent",
    "retrieval": ".retrieval",
    "synthesis": ".synthesis",
    "cvae": ".cvae",
    "diffusion": ".diffusion",
    "oracle": ".oracle",
    "far": ".oracle",
    "reference": ".oracle",
    "graspllm": ".graspllm.agent",
    "refined": ".refiner.agent",
    "fitted": ".fitted",
    "ranked": ".ranker",
    "chosen": ".chooser",
}


def hand_of(obs: dict) -> str:
    """The hand name of an env observation (its `hand` field is an index into `mg_env.HANDS`)."""
    h = obs["hand"]
    if isinstance(h, str):
        return get_hand(h).name
    names = list(HANDS)
    i = int(np.asarray(h).reshape(-1)[0])
    if not 0 <= i < len(names):
        raise ValueError(f"obs['hand'] = {i} is not an index into mg_env.HANDS {names}")
    return names[i]


class Agent:
    """A grasp generator. Subclasses set `name`, `hands` and implement `act`."""

    name: str = "agent"
    hands: tuple[str, ...] = ()  # hands this agent can produce grasps for; empty = every registered hand
    # True only for diagnostic agents (the oracle): the evaluation then adds the sample's ground-truth
    # grasp vector to obs as obs["ground_truth"]. No other agent ever sees it.
    needs_ground_truth: bool = False
    rng: np.random.Generator = np.random.default_rng(0)

    def seed(self, seed: int) -> None:
        """Reset the agent's random stream. The evaluation calls this before every sample with a
        seed derived from (run seed, sample id), so that a grasp depends only on its sample: equal
        seeds give equal grasps, whatever the order or a resumed run."""
        self.rng = np.random.default_rng(seed)

    def supports(self, hand: str) -> bool:
        return not self.hands or hand in self.hands

    def check_hand(self, hand: str) -> str:
        hand = get_hand(hand).name
        if not self.supports(hand):
            raise ValueError(f"agent {self.name!r} supports hands {list(self.hands)}, not {hand!r}")
        return hand

    def act(self, obs: dict) -> Grasp:
        raise NotImplementedError

    def act_batch(self, observations: list[dict]) -> list[Grasp]:
        """Default: one `act` per observation. Learned agents override this with one batched forward."""
        return [self.act(o) for o in observations]

    def stats(self) -> dict:
        """Agent-specific figures for the report (e.g. generation CPU time); none by default."""
        return {}

    # --- saving ------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write a trained agent to the folder `path` (agents with nothing to learn need not override)."""
        raise NotImplementedError(f"agent {self.name!r} has nothing to save")

    @classmethod
    def load(cls, path: str | Path, **kwargs) -> "Agent":
        raise NotImplementedError(f"agent {cls.name!r} cannot be loaded from a checkpoint")


def register_agent(name: str) -> Callable[[type[Agent]], type[Agent]]:
    def deco(cls: type[Agent]) -> type[Agent]:
        cls.name = name
        AGENTS[name] = cls
        return cls

    return deco


def available_agents() -> list[str]:
    return sorted(set(AGENTS) | set(BUILTIN_MODULES))


def agent_class(name: str) -> type[Agent]:
    if name not in AGENTS and name in BUILTIN_MODULES:
        importlib.import_module(BUILTIN_MODULES[name], package=__package__)
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; available: {available_agents()}")
    return AGENTS[name]


def default_checkpoint(name: str) -> Path:
    """The folder of agent `name`'s current checkpoint (`DEFAULT_CHECKPOINTS`)."""
    if name not in DEFAULT_CHECKPOINTS:
        raise ValueError(f"agent {name!r} has no default checkpoint; agents with one: {sorted(DEFAULT_CHECKPOINTS)}")
    path = CHECKPOINT_DIR / DEFAULT_CHECKPOINTS[name]
    if not path.is_dir():
        raise FileNotFoundError(f"agent {name!r}: its default checkpoint {DEFAULT_CHECKPOINTS[name]!r} is not in "
                                f"{CHECKPOINT_DIR} (a checkout of the repository ships it)")
    return path


def make_agent(name: str, checkpoint: str | Path | None = None, **kwargs) -> Agent:
    """Build agent `name` with its keyword options, or load it from `checkpoint` (a folder). An agent
    that only exists trained (the cvae) loads its default checkpoint when none is given."""
    cls = agent_class(name)
    if checkpoint is None and getattr(cls, "checkpoint_only", False):
        checkpoint = default_checkpoint(name)
    if checkpoint is not None:
        path = Path(checkpoint)
        if not path.exists():
            raise FileNotFoundError(f"agent {name!r}: checkpoint {str(path)!r} does not exist")
        return _with_named_options(name, cls, cls.load, path, **kwargs)
    return _with_named_options(name, cls, cls, **kwargs)


def _with_named_options(name: str, cls: type, build, *args, **kwargs) -> Agent:
    """build(*args, **kwargs); an option the agent does not take is a ValueError listing the ones it does."""
    try:
        return build(*args, **kwargs)
    except TypeError as e:
        if "unexpected keyword argument" not in str(e):
            raise
        import inspect

        params = inspect.signature(cls.__init__).parameters.values()
        opts = [p.name for p in params if p.name not in ("self", "model", "config", "checkpoint")
                and not p.name.startswith("_") and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)]
        raise ValueError(f"agent {name!r}: {e}; its options: {opts}") from e


def parse_agent_args(pairs: list[str] | None, flag: str = "--agent-arg") -> dict:
    """`["k=v", ...]` from the command line -> kwargs. A value is parsed as JSON when it parses; one
    that starts like a JSON list, object or string must parse (a typo there is not a plain string)."""
    out = {}
    for p in pairs or []:
        k, eq, v = p.partition("=")
        if not eq or not k:
            raise ValueError(f"{flag} {p!r} must look like key=value")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError as e:
            if v.lstrip()[:1] in ('[', '{', '"'):
                raise ValueError(f"{flag} {p!r}: the value is not valid JSON ({e.msg} at column {e.colno})") from None
            out[k] = v
    return out
