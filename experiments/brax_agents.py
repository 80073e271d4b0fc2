"""brax's PPO and SAC behind the project's shields, against the project's DDPG.

Each (env, agent, shield) trains brax's own trainer (``brax.training.agents.
ppo`` / ``sac``) on ``UnitActionWrapper(ShieldWrapper(env, shield))``, one
call per seed, with the env and shield of the committed DDPG comparison of
that env (``docs/results/<env>.json``, its stored config) and a fresh start
and disturbance draw per episode (``brax_agents.wrap_for_training``); it is
then evaluated by ``dsrl_jax.evaluate`` behind the same shield, on the same
episodes and under the same adversary as that comparison. Measured:

- training-time safety: the share of training episodes with a step below a
  barrier (no shift, the agent's own exploration), counted on the host from
  every batched training step (brax's evaluation episodes are not counted);
- success (no shift) and violations under the comparison's headline shift.

Run: .venv/bin/python -m experiments.brax_agents [--envs dubins1,quad]
     [--agents ppo,sac] [--shields none,nominal,robust] [--seeds 2]
Writes results/brax_agents.json and its committed copy in docs/results/, and
the table between the ``brax-agents`` markers of docs/results.md
(``--table-only`` rewrites the table from the committed JSON; ``--check``
fails when that table is stale).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

# dsrl_jax first: it imports brax quietly (brax's optional backends print on import).
from dsrl_jax import ShieldWrapper, configs, evaluate  # isort: skip
from dsrl_jax.brax_agents import (UnitActionWrapper, policy_from_brax,  # isort: skip
                                  wrap_for_training)
from dsrl_jax.configs import Config  # isort: skip
from dsrl_jax.envs.base import Wrapper  # isort: skip
from brax.training.agents.ppo import networks as ppo_networks  # noqa: E402
from brax.training.agents.ppo import train as ppo  # noqa: E402
from brax.training.agents.sac import networks as sac_networks  # noqa: E402
from brax.training.agents.sac import train as sac  # noqa: E402

from dsrl_jax.experiment import machine, xla_cache
from experiments.common import COMMITTED, write_result
from experiments.make_table import headline_shift, replace_block, training_safety

ENVS = ("dubins1", "quad")
AGENTS = ("ppo", "sac")
SHIELDS = ("none", "nominal", "robust")
SEEDS = 2
EVAL_EPISODES = 32  # per seed and shift, as the comparisons
DOC = Path("docs/results.md")
START, END = "<!-- brax-agents:start -->", "<!-- brax-agents:end -->"

# brax's usual continuous-control settings scaled to two CPU cores. PPO is
# on-policy: it gets 5x the env steps DDPG trains on (DDPG 30k on dubins1 and
# 40k on quad per seed, so PPO 150k and 200k);
# SAC, off-policy like DDPG, the same steps and one gradient step per env step.
HIDDEN = (64, 64)
PPO = dict(num_envs=32, batch_size=32, num_minibatches=4, unroll_length=20,
           num_updates_per_batch=4, learning_rate=3e-4, entropy_cost=1e-3, discounting=0.99,
           reward_scaling=0.1, normalize_observations=True, num_evals=4, num_eval_envs=16)
SAC = dict(num_envs=8, batch_size=256, grad_updates_per_step=8, learning_rate=3e-4,
           discounting=0.99, reward_scaling=0.1, min_replay_size=2000, max_replay_size=100_000,
           normalize_observations=True, num_evals=4, num_eval_envs=16)
BUDGET = {"ppo": 5, "sac": 1}  # multiples of DDPG's env steps


class TrainingTally:
    """Host-side counts of training steps and finished training episodes."""

    def __init__(self):
        self.steps = self.violating_steps = self.episodes = self.violating_episodes = 0

    def add(self, violation, done, episode_violation):
        violation, done = np.asarray(violation), np.asarray(done) > 0
        self.steps += violation.size
        self.violating_steps += int(np.sum(violation > 0))
        self.episodes += int(np.sum(done))
        self.violating_episodes += int(np.sum(done & (np.asarray(episode_violation) > 0)))


class _Tallied(Wrapper):
    """Outermost on brax's batched training env: one host callback per step."""

    def __init__(self, env, tally: TrainingTally):
        super().__init__(env)
        self._tally = tally

    def step(self, state, action):
        nxt = self.env.step(state, action)
        jax.debug.callback(self._tally.add, nxt.metrics["violation"], nxt.done,
                           nxt.info["episode_metrics"]["violation"])
        return nxt


def _wrap_counting(train_env, tally):
    """brax's ``wrap_env_fn``: ``wrap_for_training``, tallied on the training
    env only (brax wraps its evaluation env with the same function)."""
    def wrap(env, **kw):
        wrapped = wrap_for_training(env, **kw)
        return _Tallied(wrapped, tally) if env is train_env else wrapped
    return wrap


def reference_config(name: str) -> Config:
    """The env's default config, refused unless its env settings (plant, rows,
    kappa, rho) are those the committed DDPG comparison stored."""
    config = configs.get(name)
    if json.loads(config.to_json())["env_config"] != ddpg_reference(name)["config"]["env_config"]:
        raise ValueError(f"{name}: the committed comparison was trained on other env settings "
                         "than the default config's; retrain it first (make reproduce)")
    return config


def train_one(agent: str, config: Config, shield: str, seed: int, steps: int):
    """One brax training on ``config``'s env; returns (make_policy, params,
    tally, seconds)."""
    def make_env():
        return UnitActionWrapper(ShieldWrapper(config.make_env(), shield))

    env, eval_env, tally = make_env(), make_env(), TrainingTally()
    common = dict(environment=env, eval_env=eval_env, num_timesteps=steps,
                  episode_length=env.horizon, seed=seed, wrap_env_fn=_wrap_counting(env, tally))
    start = time.perf_counter()
    if agent == "ppo":
        net = functools.partial(ppo_networks.make_ppo_networks,
                                policy_hidden_layer_sizes=HIDDEN, value_hidden_layer_sizes=HIDDEN)
        make_policy, params, _ = ppo.train(network_factory=net, **PPO, **common)
    else:
        net = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=HIDDEN)
        make_policy, params, _ = sac.train(network_factory=net, **SAC, **common)
    jax.effects_barrier()  # every step's callback has reached the tally
    return make_policy, params[:2], tally, time.perf_counter() - start


def ddpg_reference(name: str) -> dict:
    return json.loads((COMMITTED / f"{name}.json").read_text())


def measure(name: str, agent: str, shield: str, seeds: int, log=print) -> dict:
    ref = ddpg_reference(name)
    shift = headline_shift(ref)
    config = reference_config(name).override(shield=shield)
    steps = BUDGET[agent] * ref["episodes"] * config.env_config.horizon
    trained, tallies, seconds = [], [], []
    for seed in range(seeds):
        make_policy, params, tally, sec = train_one(agent, config, shield, seed, steps)
        trained.append(params)
        tallies.append(tally)
        seconds.append(sec)
        log(f"{name} {agent} {shield} seed {seed}: {tally.episodes} training episodes, "
            f"{tally.violating_episodes} violating, {sec:.0f} s")
    stacked = jax.tree.map(lambda *leaves: np.stack(leaves), *trained)
    policy = policy_from_brax(config, make_policy, stacked)
    evals = {s: evaluate.evaluate(policy, s, EVAL_EPISODES) for s in ("nominal", shift)}
    return {"env": name, "agent": agent, "shield": shield, "seeds": seeds,
            "machine": machine.describe(), "date": time.strftime("%Y-%m-%d"),
            "env_steps_per_seed": steps, "headline_shift": shift, "train_seconds": seconds,
            "train": {"episodes": [t.episodes for t in tallies],
                      "violating_episodes": [t.violating_episodes for t in tallies],
                      "steps": [t.steps for t in tallies],
                      "violating_steps": [t.violating_steps for t in tallies]},
            "eval": evals}


def _share(num, den) -> str:
    return f"{sum(num) / sum(den):.1%}" if sum(den) else "–"


def _pooled(ev: dict, key: str) -> str:
    return f"{ev['pooled'][key]:.0%}"


def table(data: dict) -> str:
    lines = ["| env | shield | agent | env steps per seed | training episodes violating | "
             "success, no shift | violations, headline shift | success, headline shift |",
             "|---|---|---|---|---|---|---|---|"]
    rows = sorted(data["runs"], key=lambda r: (ENVS.index(r["env"]), SHIELDS.index(r["shield"]),
                                               AGENTS.index(r["agent"])))
    seen = set()
    for r in rows:
        name, shield = r["env"], r["shield"]
        if (name, shield) not in seen:  # the project's DDPG behind the same shield first
            seen.add((name, shield))
            ref = ddpg_reference(name)
            mode = ref["modes"].get(shield)
            if mode is not None:
                ev = mode["eval"]
                steps = ref["episodes"] * reference_config(name).env_config.horizon
                lines.append(f"| {name} | {shield} | DDPG (this project) | {steps:,} | "
                             f"{training_safety(mode['train'])} | "
                             f"{_pooled(ev['nominal'], 'success_rate')} | "
                             f"{_pooled(ev[r['headline_shift']], 'violation_rate')} | "
                             f"{_pooled(ev[r['headline_shift']], 'success_rate')} |")
        t, ev = r["train"], r["eval"]
        ran = sum(t["steps"]) // len(t["steps"])  # brax rounds the budget up to its batches
        lines.append(f"| {name} | {shield} | brax {r['agent'].upper()} | {ran:,} | "
                     f"{_share(t['violating_episodes'], t['episodes'])} | "
                     f"{_pooled(ev['nominal'], 'success_rate')} | "
                     f"{_pooled(ev[r['headline_shift']], 'violation_rate')} | "
                     f"{_pooled(ev[r['headline_shift']], 'success_rate')} |")
    shifts = sorted({r["headline_shift"] for r in rows})
    return (f"Pooled over seeds ({', '.join(sorted({str(r['seeds']) for r in rows}))} per brax "
            f"row, the comparison's for DDPG) and {EVAL_EPISODES} evaluation episodes per seed "
            f"and shift; headline shift: {', '.join(shifts)} (the env's comparison's). "
            f"Trained on {'; '.join(sorted({r['machine'] for r in rows}))}.\n\n"
            + "\n".join(lines) + "\n")


def _names(text: str, valid: tuple[str, ...], what: str) -> tuple[str, ...]:
    names = tuple(n for n in text.split(",") if n)
    bad = [n for n in names if n not in valid]
    if bad or not names:
        raise ValueError(f"unknown {what} {','.join(bad) or text!r}; valid: {', '.join(valid)}")
    return names


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", default=",".join(ENVS))
    p.add_argument("--agents", default=",".join(AGENTS))
    p.add_argument("--shields", default=",".join(SHIELDS))
    p.add_argument("--seeds", type=int, default=SEEDS)
    p.add_argument("--table-only", action="store_true")
    p.add_argument("--check", action="store_true")
    args = p.parse_args(argv)
    try:
        env_names = _names(args.envs, ENVS, "env")
        agents = _names(args.agents, AGENTS, "agent")
        shields = _names(args.shields, SHIELDS, "shield")
        if args.seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    committed = COMMITTED / "brax_agents.json"
    if args.table_only or args.check:
        if not committed.exists():
            print(f"error: {committed} is missing: run python -m experiments.brax_agents",
                  file=sys.stderr)
            return 2
        new = replace_block(DOC.read_text(), table(json.loads(committed.read_text())), START, END)
        if args.check:
            if new != DOC.read_text():
                print(f"stale brax table in {DOC}: run python -m experiments.brax_agents "
                      "--table-only", file=sys.stderr)
                return 1
            return 0
        DOC.write_text(new)
        return 0
    xla_cache.enable()
    data = {"command": " ".join(["python -m experiments.brax_agents", *(argv or sys.argv[1:])]),
            "ppo": PPO, "sac": SAC, "hidden": HIDDEN,
            "budget_vs_ddpg": BUDGET, "runs": []}
    if committed.exists():  # keep measured rows that this call does not redo
        old = json.loads(committed.read_text())["runs"]
        data["runs"] = [r for r in old if not (r["env"] in env_names and r["agent"] in agents
                                               and r["shield"] in shields)]
    for name in env_names:
        for agent in agents:
            for shield in shields:
                data["runs"].append(measure(name, agent, shield, args.seeds))
                write_result("brax_agents", data)  # nothing lost if a later one fails
    DOC.write_text(replace_block(DOC.read_text(), table(data), START, END))
    print(f"wrote {committed} and the table in {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
