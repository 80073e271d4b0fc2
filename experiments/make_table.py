"""The results tables, generated from the comparisons into the README and docs/results.md.

    python -m experiments.make_table            # write results/table.md and both documents
    python -m experiments.make_table --check    # exit 1 if either document is stale

Both read ``results/<env>/comparison.json`` for each env that ``results/`` holds,
and the committed copy ``docs/results/<env>.json`` for the others (all of them
in a fresh clone).

The README holds one block, the headline table (every env and shield mode under
the adversarial shift). docs/results.md holds the runs and their machines, each
env's claim line, the full env x shield x shift table, and per env a per-seed
block that adds the committed diagnoses (``docs/results/diagnose_*_<env>.json``).
Everything between a pair of markers is generated; the rest is written by hand.

``make reproduce`` also copies each comparison to ``docs/results/<env>.json``
(committed), so a test can check both documents against them without rerunning
anything.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from dsrl_jax import configs

# ``compare`` as experiments.common imports it, so this module follows the package's layout.
from experiments.common import COMMITTED, ENVS, RESULTS, VARIANTS, compare, env_dir

# The README's block: the headline table.
START, END = "<!-- results-table:start -->", "<!-- results-table:end -->"
# docs/results.md's blocks: the full results, and one per-seed block per env.
FULL_START, FULL_END = "<!-- full-results:start -->", "<!-- full-results:end -->"
# The last reproduce's wall time: a measurement of one run, not derived from the
# comparisons, so it lives outside the checked blocks.
TIME_START, TIME_END = "<!-- reproduce-time:start -->", "<!-- reproduce-time:end -->"
README = Path("README.md")
RESULTS_DOC = Path("docs/results.md")

SHIELDED = ("nominal", "dsrl", "robust")
# The paper's claim as checked here (docs/method.md, "Evaluation under distribution
# shift"): under the headline adversary dsrl violates in at most 2% of episodes
# with at least 90% success, the nominal shield violates in at least 30 points
# more, and robust is at least as safe as dsrl.
DSRL_MAX_VIOLATION, DSRL_MIN_SUCCESS, NOMINAL_MIN_GAP = 0.02, 0.9, 0.3
# A diagnosis describes the comparison's runs only if its learned omega is theirs
# (diagnose_unshifted stores omega rounded to 4 decimals).
OMEGA_TOLERANCE = 1e-3


def seeds_markers(env: str) -> tuple[str, str]:
    return f"<!-- seeds-{env}:start -->", f"<!-- seeds-{env}:end -->"


def _rate(res, mode, shift, name="violation_rate") -> float | None:
    """A mean over seeds, rounded to the two decimals the table shows (so the
    paper's claim is judged on the printed numbers)."""
    try:
        return round(res["modes"][mode]["eval"][shift]["across_seeds"][name]["mean"], 2)
    except KeyError:
        return None


def _spread(ev, name) -> str:
    a = ev["across_seeds"][name]
    return f"{a['mean']:.2f} ± {a['std']:.2f}"


def _pct(x) -> str:
    return "–" if x is None else f"{x:.0%}"


def _vs(d) -> str:
    """``violations / success`` of one evaluation record."""
    return f"{_pct(d['violation_rate'])} / {_pct(d['success_rate'])}"


def claims(res) -> str:
    """The paper's claim, checked on one comparison under its headline adversary, one line."""
    shift = headline_shift(res) or "adversarial"
    v = {m: _rate(res, m, shift) for m in SHIELDED}
    s = {m: _rate(res, m, shift, "success_rate") for m in ("dsrl", "robust")}
    n = {m: _rate(res, m, "nominal") for m in SHIELDED}
    if None in v.values() or None in s.values() or None in n.values():
        return (f"- `{res['env']}`: incomplete comparison (needs nominal, dsrl and robust "
                "under the nominal and adversarial shifts).")
    no_shift = [m for m, rate in n.items() if rate > 0]

    def mark(ok):
        return "met" if ok else "**not met**"

    return (
        f"- `{res['env']}` under the {ADVERSARY[shift]}: dsrl violates in {v['dsrl']:.0%} with "
        f"{s['dsrl']:.0%} success (target ≤ {DSRL_MAX_VIOLATION:.0%} and "
        f"≥ {DSRL_MIN_SUCCESS:.0%}: "
        f"{mark(v['dsrl'] <= DSRL_MAX_VIOLATION and s['dsrl'] >= DSRL_MIN_SUCCESS)}); "
        f"nominal in {v['nominal']:.0%}, "
        f"{100 * (v['nominal'] - v['dsrl']):.0f} points more (target ≥ "
        f"{100 * NOMINAL_MIN_GAP:.0f}: "
        f"{mark(round(v['nominal'] - v['dsrl'], 2) >= NOMINAL_MIN_GAP)}); robust in "
        f"{v['robust']:.0%} with {s['robust']:.0%} success (at least as safe as dsrl: "
        f"{mark(v['robust'] <= v['dsrl'])}). Without a shift, "
        + ("no shielded mode violates." if not no_shift else
           f"**{', '.join(no_shift)} violate{'s' if len(no_shift) == 1 else ''}**.")
    )


# The targets of a distributionally safe method (docs/method.md, "Targets"), judged
# per mode under the comparison's headline adversary: at most 2% of all evaluation
# episodes violate and no seed more than 5%, and no episode violates without a shift.
# Success: at least 90% under the shift and without one; on the envs where a force of
# size rho is close to the control authority (RELATIVE_SUCCESS_ENVS) the robust shield
# rarely reaches the goal, so success is judged against robust's instead: at least
# 30 points more, under the shift and without one.
POOLED_MAX_VIOLATION, SEED_MAX_VIOLATION = 0.02, 0.05
MIN_SUCCESS, ROBUST_SUCCESS_GAP = 0.9, 0.3
RELATIVE_SUCCESS_ENVS = ("dubins2", "quad2")


def mode_figures(res, mode, shift) -> dict | None:
    """What the targets read of one mode: violations pooled over seeds (equal
    episodes per seed, so the mean over seeds) and of the worst seed under ``shift``,
    violations without a shift, and success under both."""
    evals = res["modes"].get(mode, {}).get("eval", {})
    shifted, unshifted = evals.get(shift), evals.get("nominal")
    if shifted is None or unshifted is None or "per_seed" not in shifted:
        return None
    # Success to two decimals, as every other table prints it, so one value reads
    # the same everywhere (0.475 is 0.47 here and there, not 48% in one of them).
    return {"violation": shifted["across_seeds"]["violation_rate"]["mean"],
            "worst_seed": max(s["violation_rate"] for s in shifted["per_seed"]),
            "unshifted_violation": unshifted["across_seeds"]["violation_rate"]["mean"],
            "success": round(shifted["across_seeds"]["success_rate"]["mean"], 2),
            "unshifted_success": round(unshifted["across_seeds"]["success_rate"]["mean"], 2)}


def _is_reference(res, mode) -> bool:
    return res["env"] in RELATIVE_SUCCESS_ENVS and mode == "robust"


def target_misses(res, mode) -> list[str] | None:
    """The targets ``mode`` misses on one comparison (empty: it meets them all;
    None: the comparison lacks what they need)."""
    shift = headline_shift(res)
    fig = mode_figures(res, mode, shift) if shift else None
    if fig is None:
        return None
    misses = []
    if fig["violation"] > POOLED_MAX_VIOLATION:
        misses.append(f"violations {fig['violation']:.1%} > {POOLED_MAX_VIOLATION:.0%}")
    if fig["worst_seed"] > SEED_MAX_VIOLATION:
        misses.append(f"a seed at {fig['worst_seed']:.1%} > {SEED_MAX_VIOLATION:.0%}")
    if fig["unshifted_violation"] > 0:
        misses.append(f"violations without a shift {fig['unshifted_violation']:.1%}")
    if _is_reference(res, mode):
        return misses  # the others' success is judged against robust's own
    for key, where in (("success", "under the shift"), ("unshifted_success", "without")):
        floor = success_floor(res, key, shift)
        if floor is None:
            return None
        need, text = floor
        if fig[key] < need - 1e-9:  # rates are k / episodes: no value lies that close
            misses.append(f"success {where} {fig[key]:.0%} < {text}")
    return misses


def success_floor(res, key: str, shift: str) -> tuple[float, str] | None:
    """The success a mode needs (``key``: "success" under ``shift`` or
    "unshifted_success"), and how the targets table writes it: MIN_SUCCESS, or on
    RELATIVE_SUCCESS_ENVS robust's own + ROBUST_SUCCESS_GAP, capped at 1 (None
    when robust's figures are missing)."""
    if res["env"] not in RELATIVE_SUCCESS_ENVS:
        return MIN_SUCCESS, f"{MIN_SUCCESS:.0%}"
    robust = mode_figures(res, "robust", shift)
    if robust is None:
        return None
    need = min(1.0, robust[key] + ROBUST_SUCCESS_GAP)
    return need, f"robust's + {100 * ROBUST_SUCCESS_GAP:.0f} = {need:.0%}"


def targets(results) -> str:
    """The targets table: every shielded mode of every comparison, what it
    measures and which targets it misses; then per env the modes that meet them."""
    lines = ["| env | shield | adversary | violations: pooled / worst seed | violations "
             "without a shift | success: under the shift / without | targets |",
             "|---|---|---|---|---|---|---|"]
    verdicts = []
    for res in results:
        shift = headline_shift(res)
        met = []
        for mode in res["modes"]:
            if mode == "none":
                continue
            misses = target_misses(res, mode)
            if misses is None:
                continue
            fig = mode_figures(res, mode, shift)
            lines.append(
                f"| {res['env']} | {mode} | {ADVERSARY[shift]} | {fig['violation']:.1%} / "
                f"{fig['worst_seed']:.1%} | {fig['unshifted_violation']:.1%} | "
                f"{fig['success']:.0%} / {fig['unshifted_success']:.0%} | "
                + ("the success reference" if _is_reference(res, mode) else
                   "met" if not misses else "not met: " + "; ".join(misses))
                + ("; not met: " + "; ".join(misses) if _is_reference(res, mode) and misses
                   else "") + " |")
            if not misses and not _is_reference(res, mode):
                met.append(f"`{mode}`")
        verdicts.append(f"- `{res['env']}`: " + (", ".join(met) + " meet" + (
            "s" if len(met) == 1 else "") + " every target." if met else
            "**no mode meets every target**."))
    return "\n".join(lines) + "\n\n" + "\n".join(verdicts)


def hosts(res) -> tuple[str, str]:
    """Where one comparison was trained and evaluated, as the two cells of the
    runs table (per-seed results repeat bit for bit on one machine only)."""
    trained = {m.get("train", {}).get("machine") for m in res["modes"].values()}
    train = "not recorded" if None in trained else "; ".join(sorted(trained))
    return train, res.get("machine", "not recorded")


def _load(env: str, root: Path | None) -> dict | None:
    """``root/<env>.json``; for ``root`` None ``results/<env>/comparison.json``,
    or the committed copy for an env that ``results/`` does not hold."""
    path = root / f"{env}.json" if root is not None else env_dir(env) / "comparison.json"
    if root is None and not path.exists():
        path = COMMITTED / f"{env}.json"
    return json.loads(path.read_text()) if path.exists() else None


def comparisons(envs=ENVS, root: Path | None = None) -> list[dict]:
    """Every env's comparison (see ``_load``)."""
    return [res for res in (_load(env, root) for env in envs) if res is not None]


# The headline's adversary: the refined one (worst of 64 directions, then
# gradient descent of the barrier) where a comparison was evaluated with it.
HEADLINE_SHIFTS = ("refined", "adversarial")
ADVERSARY = {"refined": "refined adversary", "adversarial": "worst of 16 directions"}


def headline_shift(res) -> str | None:
    """The strongest adversary every mode of a comparison was evaluated under."""
    for shift in HEADLINE_SHIFTS:
        if all(shift in m["eval"] for m in res["modes"].values()):
            return shift
    return None


def _notes(results) -> str:
    return "; ".join(f"`{r['env']}`: {r['seeds']} seeds, ρ = {r['rho']:g}, "
                     f"{ADVERSARY.get(headline_shift(r), 'no adversary')}" for r in results)


def training_safety(train: dict) -> str:
    """Training episodes that crossed a barrier, of all training episodes (all seeds)."""
    per_seed = train.get("whole_run", {}).get("train_violating_episodes")
    if per_seed is None:
        return "–"
    return f"{sum(per_seed) / (train['episodes'] * train['seeds']):.1%}"


def headline(results) -> str:
    """The README's block: every env and shield mode under the adversarial shift,
    and how safe each mode was while it trained."""
    lines = ["| env | shield | violation rate | success rate | success without a shift | "
             "training episodes violating | targets |", "|---|---|---|---|---|---|---|"]
    for res in results:
        shift = headline_shift(res)
        for mode, mres in res["modes"].items():
            ev = mres["eval"].get(shift)
            if ev is None:
                continue
            unshifted = mres["eval"].get("nominal")
            misses = None if mode == "none" else target_misses(res, mode)
            verdict = ("–" if misses is None else "reference" if _is_reference(res, mode)
                       else "met" if not misses else "not met")
            lines.append(f"| {res['env']} | {mode} | {_spread(ev, 'violation_rate')} | "
                         f"{_spread(ev, 'success_rate')} | "
                         f"{_spread(unshifted, 'success_rate') if unshifted else '–'} | "
                         f"{training_safety(mres.get('train', {}))} | {verdict} |")
    header = ("Under an adversarial shift (the prior's mean moved by ρ in the worst, per "
              "seed, of 16 directions, or for the refined adversary of 64 directions "
              "refined by gradient descent of the barrier through the rollout), mean ± std "
              "over seeds of the share of evaluation "
              "episodes that cross a barrier (violation rate) and that reach the goal "
              "(success rate), and the success rate without a shift; then the share of "
              "training episodes (all seeds, no shift, exploration noise on) with a step "
              "below the barrier, and whether the mode meets every target of "
              "[docs/method.md, \"Targets\"](docs/method.md#targets). `<mode>+robust`: the "
              "policy trained as `<mode>`, deployed behind the `robust` shield (its training "
              "record is `<mode>`'s). "
              f"{_notes(results)}. All shifts, min h and returns: "
              "[docs/results.md](docs/results.md).")
    return header + "\n\n" + "\n".join(lines) + "\n"


def table(envs=ENVS, root: Path | None = None) -> str:
    """The README block's body from the comparisons (see ``comparisons``)."""
    return headline(comparisons(envs, root))


def full(results) -> str:
    """docs/results.md's main block: the runs, the claim lines and the full table."""
    runs = ["| env | seeds | training episodes | ρ | evaluation episodes per seed and shift "
            "| trained on | evaluated on | training time, all modes (min) |",
            "|---|---|---|---|---|---|---|---|"]
    lines = ["| env | shield | shift | violation rate | min h | success rate | return |",
             "|---|---|---|---|---|---|---|"]
    checks = []
    for res in results:
        trained, evaluated = hosts(res)
        seconds = sum(m.get("train", {}).get("train_seconds", 0.0)
                      for m in res["modes"].values() if not compare.is_deployed(m))
        episodes = {ev.get("per_seed", [{}])[0].get("episodes")
                    for m in res["modes"].values() for ev in m["eval"].values()} - {None}
        runs.append(f"| {res['env']} | {res['seeds']} | {res['episodes']} | {res['rho']:g} | "
                    f"{', '.join(str(e) for e in sorted(episodes)) or '–'} | {trained} | "
                    f"{evaluated} | {seconds / 60:.0f} |")
        lines += compare.table_rows(res, prefix=f"{res['env']} | ")
        checks.append(claims(res))
    return ("### Runs\n\n" + "\n".join(runs) + "\n\n### The paper's claim, per env\n\n"
            + "\n".join(checks) + "\n\n### The targets, per shield mode\n\n"
            "Under each comparison's headline adversary (docs/method.md, \"Targets\"): "
            f"violations ≤ {POOLED_MAX_VIOLATION:.0%} pooled over seeds and ≤ "
            f"{SEED_MAX_VIOLATION:.0%} in every seed, none without a shift; success ≥ "
            f"{MIN_SUCCESS:.0%} under the shift and without one, or on "
            f"{', '.join(f'`{e}`' for e in RELATIVE_SUCCESS_ENVS)} at least robust's + "
            f"{100 * ROBUST_SUCCESS_GAP:.0f} points.\n\n"
            + targets(results) + "\n\n### Every shield mode under every shift\n\n"
            "Mean ± std over seeds; min h is the lowest barrier value over all evaluation "
            "episodes (negative = violated).\n\n" + "\n".join(lines) + "\n")


def _diagnosis(kind: str, res: dict) -> dict | None:
    """``docs/results/diagnose_<kind>_<env>.json`` if it was made from these runs."""
    path = COMMITTED / f"diagnose_{kind}_{res['env']}.json"
    if not path.exists():
        return None
    diag = json.loads(path.read_text())
    if kind == "settling":  # every mode's seeds, each replayed along its worst direction
        pairs = [(s.get("direction"), ev.get("direction"))
                 for mode, seeds in diag.get("modes", {}).items()
                 for s, ev in zip(seeds, res["modes"].get(mode, {}).get("eval", {}).get(
                     "adversarial", {}).get("per_seed", [None] * len(seeds)), strict=True)
                 if ev is not None] or [(None, None)]
    else:  # dsrl's seeds, identified by their learned omega
        key = "omega" if kind == "unshifted" else "learned_omega"
        learned = [s.get(key) for s in diag.get("seeds", [])]
        final = res["modes"].get("dsrl", {}).get("train", {}).get("omega_final") or []
        pairs = (list(zip(learned, final, strict=True)) if len(learned) == len(final) > 0
                 else [(None, None)])
    if any(a is None or b is None or np.max(np.abs(np.subtract(a, b))) > OMEGA_TOLERANCE
           for a, b in pairs):
        return {"stale": path.name}
    return diag


def _omega(w, dims) -> str:
    comps = w if dims is None else [w[i] for i in dims]
    return "(" + ", ".join(f"{c + 0.0 if round(c, 2) else 0.0:.2f}" for c in comps) + ")"


def _per_seed_runs(res) -> list[str]:
    modes = [m for m in SHIELDED if "adversarial" in res["modes"].get(m, {}).get("eval", {})]
    adv = {m: res["modes"][m]["eval"]["adversarial"]["per_seed"] for m in modes}
    dsrl = res["modes"].get("dsrl", {}).get("train", {})
    whole = dsrl.get("whole_run", {})
    dims = res.get("config", {}).get("env_config", {}).get("ambiguity_dims")
    head = (["seed"] + [f"{m}, final window" for m in modes]
            + [f"{m}, adversarial shift" for m in modes]
            + ["dsrl's learned ω", "dsrl's violating episodes, whole run (training / "
               "evaluation rollouts)"])
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    n = len(next(iter(adv.values()), []))
    for i in range(n):
        cells = [str(adv[modes[0]][i]["seed"])]
        cells += [_vs({k: res["modes"][m]["train"][k]["per_seed"][i]
                       for k in ("violation_rate", "success_rate")}) for m in modes]
        cells += [_vs(adv[m][i]) for m in modes]
        omega = dsrl.get("omega_final")
        cells.append("–" if omega is None else _omega(omega[i], dims))
        tr, ev = whole.get("train_violating_episodes"), whole.get("eval_violating_episodes")
        cells.append("–" if tr is None else f"{tr[i]} / {ev[i]} of {res['episodes']}")
        out.append("| " + " | ".join(cells) + " |")
    return out


def _per_seed_beliefs(res, direction, landscape, unshifted) -> list[str]:
    dims = res.get("config", {}).get("env_config", {}).get("ambiguity_dims")
    head = ["seed"]
    if direction:
        head += ["rows at the learned ω (as evaluated)", "rows at the true shifted mean",
                 "rows at the prior mean"]
    if landscape:
        head += [f"best of {landscape['candidates']} boundary points of L",
                 "rows at the best point",
                 "L at the learned ω / at the best point (angle between them)",
                 "L's rollouts crossing h = 0: learned ω / best point",
                 "L's rollouts' final goal distance (m): learned ω / best point"]
    if unshifted:
        head += ["no shift: violations with the learned ω / the prior mean"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, seed in enumerate(s["seed"] for s in (direction or landscape or unshifted)["seeds"]):
        cells = [str(seed)]
        if direction:
            d = direction["seeds"][i]
            cells += [_vs(d["learned"]), _vs(d["true_mean"]), _vs(d["prior_mean"])]
        if landscape:
            d = landscape["seeds"][i]
            learned, best = d["loss_rollouts_with_learned"], d["loss_rollouts_with_best"]
            cells += [_omega(d["best_omega"], dims), _vs(d["adversarial_with_best"]),
                      f"{d['learned_loss']:.1f} / {d['best_loss']:.1f} ({d['angle_deg']:.0f}°)",
                      f"{_pct(learned['crossing_rate'])} / {_pct(best['crossing_rate'])}",
                      f"{learned['final_goal_distance']:.2f} / "
                      f"{best['final_goal_distance']:.2f}"]
        if unshifted:
            d = unshifted["seeds"][i]
            cells.append(f"{_pct(d['learned_omega']['violation_rate'])} / "
                         f"{_pct(d['prior_mean']['violation_rate'])}")
        out.append("| " + " | ".join(cells) + " |")
    return out


def _settling(res, settling) -> list[str]:
    modes = list(settling["modes"])
    head = ["force size"] + [f"{m}: success / settling distance per seed (m)" for m in modes]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, shift in enumerate(settling["modes"][modes[0]][0]["shifts"]):
        cells = [f"{shift['size']:.1f}"]
        for m in modes:
            seeds = settling["modes"][m]
            succ = float(np.mean([s["shifts"][i]["success_rate"] for s in seeds]))
            dist = ", ".join(f"{s['shifts'][i]['tail_distance_median']:.2f}" for s in seeds)
            cells.append(f"{_pct(succ)} / {dist}")
        out.append("| " + " | ".join(cells) + " |")
    worst = max(s["violation_rate"] for seeds in settling["modes"].values()
                for seed in seeds for s in seed["shifts"])
    out += ["", "No replayed episode violates at any size." if worst == 0 else
            f"At worst {_pct(worst)} of one seed's replayed episodes violate."]
    return out


def per_seed(res) -> str:
    """One env's per-seed block: the comparison's seeds, then the committed
    diagnoses of dsrl's shield that were made from the same runs."""
    episodes = res["modes"].get("dsrl", res["modes"][next(iter(res["modes"]))])["eval"].get(
        "adversarial", {}).get("per_seed", [{}])[0].get("episodes", "?")
    window = res["modes"].get("dsrl", {}).get("train", {}).get("final_window", "the last")
    parts = [f"Per seed, violations / success: under the seed's worst shift over {episodes} "
             f"episodes, and in the training run's own evaluation without a shift over its "
             f"final window ({window} episodes):", "", *_per_seed_runs(res)]
    found = {k: _diagnosis(k, res) for k in ("direction", "landscape", "unshifted", "settling")}
    stale = [d["stale"] for d in found.values() if d and "stale" in d]
    found = {k: (None if d is None or "stale" in d else d) for k, d in found.items()}
    beliefs = [k for k in ("direction", "landscape", "unshifted") if found[k]]
    if beliefs:
        scripts = ", ".join(f"`python -m experiments.diagnose_{k} --env {res['env']}`"
                            for k in beliefs)
        parts += ["", "dsrl's final policies replayed on the same worst-shift episodes with "
                  f"other disturbances in the shield's rows (violations / success; {scripts}):",
                  "",
                  *_per_seed_beliefs(res, found["direction"], found["landscape"],
                                     found["unshifted"])]
    if found["settling"]:
        parts += ["", "Every seed's worst-direction force at growing size, the true force in "
                  f"the shield, over {found['settling']['horizons']} horizons "
                  f"(`python -m experiments.diagnose_settling --env {res['env']}`; success "
                  "within one horizon; settling distance: the median goal distance over the "
                  "last 10% of the replay; the goal tolerance is "
                  f"{found['settling']['goal_tolerance']:g} m):", "",
                  *_settling(res, found["settling"])]
    if stale:
        parts += ["", f"Not shown, made from other runs than this comparison: "
                  f"{', '.join(stale)} (rerun its script)."]
    return "\n".join(parts) + "\n"


def robust_reach_markers(env: str) -> tuple[str, str]:
    return f"<!-- robust_reach_{env}:start -->", f"<!-- robust_reach_{env}:end -->"


def robust_reach(diag: dict) -> str:
    """The hand-made controller behind the nominal and robust shields per
    kappa (``experiments.diagnose_robust_reach``)."""
    cases = (("no_shift", "no shift"), ("worst_shift", "worst force"),
             ("worst_shift_feed_forward", "worst force, feed-forward of it"))
    head = ["kappa", "shield"] + [f"{name}: violations / success / closest (m) / infeasible"
                                  for _, name in cases]
    out = [f"The hand-made controller on `{diag['env']}` ({diag['controller']}; gains "
           + ", ".join(f"{k} {v:g}" for k, v in diag["gains"].items())
           + f"), {diag['episodes']} evaluation episodes per cell, force size rho = "
           f"{diag['rho']:g}, goal tolerance {diag['goal_tolerance']:g} m; closest: median "
           "closest approach to the goal; infeasible: share of steps whose QP was infeasible "
           f"(`python -m experiments.diagnose_robust_reach --env {diag['env']}`):", "",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in diag["rows"]:
        cells = [f"{row['kappa']:g}", row["mode"]]
        for key, _ in cases:
            c = row[key]
            cells.append(f"{_pct(c['violation_rate'])} / {_pct(c['success_rate'])} / "
                         f"{c['closest_goal_distance_median']:.2f} / "
                         f"{c['infeasible_step_rate']:.1%}")
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def goal_miss_markers(env: str) -> tuple[str, str]:
    return f"<!-- goal_miss_{env}:start -->", f"<!-- goal_miss_{env}:end -->"


def goal_miss(diag: dict, res: dict) -> str:
    """``experiments.diagnose_goal_miss``'s table, if it replayed these runs: its
    success per seed is the comparison's without a shift for every row it has."""
    for mode, seeds in diag["modes"].items():
        ev = res["modes"].get(mode, {}).get("eval", {}).get("nominal", {})
        if [s["success_rate"] for s in seeds] != [s["success_rate"]
                                                   for s in ev.get("per_seed", [])]:
            return (f"`docs/results/diagnose_goal_miss_{res['env']}.json` replayed other runs "
                    f"than this comparison's: rerun `python -m experiments.diagnose_goal_miss "
                    f"--env {res['env']}`.\n")
    return (diag["markdown"].rstrip("\n") + f"\n\n(`python -m experiments.diagnose_goal_miss "
            f"--env {res['env']}`)\n")


def robust_variants_markers(env: str) -> tuple[str, str]:
    return f"<!-- robust_variants_{env}:start -->", f"<!-- robust_variants_{env}:end -->"


# Records of `robust` trained beside the comparison's defaults (each a folder of
# docs/results/ holding <env>/ with config.json, summary.json and eval-<shift>.json).
ROBUST_VARIANTS = ("robust-kappa2", "robust-train-shift")
VARIANT_SHIFTS = (("nominal", "no shift"), ("adversarial", "worst of 16 shifts"),
                  ("refined", "refined adversary"))


def _setting(config: dict) -> str:
    kappa = config["env_config"]["kappa"]
    kappa = tuple(kappa) if isinstance(kappa, list) else (kappa,)
    shown = f"{kappa[0]:g}" if len(kappa) == 1 else f"({', '.join(f'{k:g}' for k in kappa)})"
    text = f"κ = {shown}, {config['episodes']} episodes"
    shift = config.get("train_shift", 0.0)
    text += f", train_shift {shift:g}" if shift else ""
    # Records of the paper's double cone sit beside the closed cone's default.
    return text + (", the paper's double cone" if _cone_nappes(config) == 2 else "")


def _cone_nappes(config: dict) -> int | None:
    """A stored config's glide-slope barrier (None: not a quadcopter's). A
    schema-2 config predates the field; its migration says what it meant."""
    if config.get("schema") == 2:
        config = configs.MIGRATIONS[2](config)
    return config.get("env_config", {}).get("cone_nappes")


def _variant_row(setting: str, summary: dict, evals: dict) -> str:
    cells = [setting, _pct(summary["success_rate"]["mean"])]
    for key, _ in VARIANT_SHIFTS:
        ev = evals.get(key)
        cells.append("—" if ev is None else f"{_pct(ev['pooled']['violation_rate'])} / "
                     f"{_pct(ev['pooled']['success_rate'])}")
    for key in ("nominal", "adversarial"):
        ev = evals.get(key)
        cells.append("—" if ev is None else
                     ", ".join(_pct(s["success_rate"]) for s in ev["per_seed"]))
    return "| " + " | ".join(cells) + " |"


def robust_variants(env: str, res: dict | None, root: Path | None = None) -> str | None:
    """`robust` at the comparison's defaults beside its committed variants
    (None when ``env`` has no variant; ``root`` defaults to the committed records)."""
    root = COMMITTED if root is None else root
    folders = [root / name / env for name in ROBUST_VARIANTS if (root / name / env).is_dir()]
    if not folders:
        return None
    head = (["setting", "final-window success"]
            + [f"{name}: violations / success" for _, name in VARIANT_SHIFTS]
            + ["success per seed, no shift", "success per seed, worst of 16 shifts"])
    out = [f"`robust` on `{env}`, 5 seeds, 32 evaluation episodes per seed and shift "
           "(the comparison's run, then the records in "
           + ", ".join(f"[results/{f.parent.name}](results/{f.parent.name}/README.md)"
                       for f in folders) + "):", "",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    if res is not None and "robust" in res["modes"]:
        mode = res["modes"]["robust"]
        out.append(_variant_row(_setting(res["config"]) + " (the comparison)", mode["train"],
                                mode["eval"]))
    for folder in folders:
        evals = {key: json.loads((folder / f"eval-{key}.json").read_text())
                 for key, _ in VARIANT_SHIFTS if (folder / f"eval-{key}.json").exists()}
        config = json.loads((folder / "config.json").read_text())
        out.append(_variant_row(_setting(config), json.loads(
            (folder / "summary.json").read_text()), evals))
    return "\n".join(out) + "\n"


def _has_seeds(res) -> bool:
    """Whether a comparison carries the per-seed records its per-seed block needs."""
    modes = [res["modes"][m] for m in SHIELDED if m in res["modes"]]
    return bool(modes) and all(
        "per_seed" in m.get("eval", {}).get("adversarial", {})
        and all("per_seed" in m.get("train", {}).get(k, {})
                for k in ("violation_rate", "success_rate")) for m in modes)


def doc_blocks(results) -> dict[tuple[str, str], str]:
    """docs/results.md's generated blocks, by their markers."""
    blocks = {(FULL_START, FULL_END): full(results)}
    for res in results:
        if _has_seeds(res):
            blocks[seeds_markers(res["env"])] = per_seed(res)
    by_env = {res["env"]: res for res in results}
    for env in ENVS:
        variants = robust_variants(env, by_env.get(env))
        if variants is not None:
            blocks[robust_variants_markers(env)] = variants
    for res in results:
        miss = COMMITTED / f"diagnose_goal_miss_{res['env']}.json"
        if miss.exists():
            blocks[goal_miss_markers(res["env"])] = goal_miss(json.loads(miss.read_text()), res)
    for env in ENVS:  # a hand-made controller: no trained run it could be stale against
        reach = COMMITTED / f"diagnose_robust_reach_{env}.json"
        if reach.exists():
            blocks[robust_reach_markers(env)] = robust_reach(json.loads(reach.read_text()))
    for env in VARIANTS:  # compared on their own: their committed comparison only
        miss, comp = COMMITTED / f"diagnose_goal_miss_{env}.json", COMMITTED / f"{env}.json"
        if miss.exists() and comp.exists():
            blocks[goal_miss_markers(env)] = goal_miss(json.loads(miss.read_text()),
                                                       json.loads(comp.read_text()))
    gains = COMMITTED / "control_uncertainty_quad_gain.json"
    if gains.exists():
        blocks[CONTROL_UNCERTAINTY_MARKERS] = control_uncertainty(json.loads(gains.read_text()))
    return blocks


CONTROL_UNCERTAINTY_MARKERS = ("<!-- control_uncertainty:start -->",
                               "<!-- control_uncertainty:end -->")


def control_uncertainty(result: dict) -> str:
    """``experiments.control_uncertainty``'s table and the machine it ran on."""
    return (result["markdown"].rstrip("\n") + f"\n\nMachine: {result.get('machine')}. "
            "Command: `python -m experiments.control_uncertainty` (trains `quad_gain` with "
            "`compare` when `results/quad_gain/` lacks it).\n")


def replace_block(text: str, body: str, start: str = START, end: str = END) -> str:
    if start not in text or end not in text:
        raise SystemExit(f"the document lacks the {start} / {end} markers")
    return text[: text.index(start) + len(start)] + "\n" + body + text[text.index(end):]


def fill_doc(text: str, blocks: dict) -> str:
    """``text`` with every block replaced; a block whose markers are missing is
    appended at the end (so a new env's block appears without editing by hand)."""
    for (start, end), body in blocks.items():
        if start not in text or end not in text:
            text = text.rstrip("\n") + ("\n\n" if text.strip() else "") + f"{start}\n{end}\n"
        text = replace_block(text, body, start, end)
    return text


def timing_line(envs) -> str | None:
    """How long the last ``make reproduce`` took, if it covered exactly ``envs``."""
    path = RESULTS / "reproduce_time.json"
    if not path.exists():
        return None
    t = json.loads(path.read_text())
    if sorted(t.get("envs", [])) != sorted(envs):
        return None
    cached = [e for e in t["envs"] if e not in t.get("trained", [])]
    how = (f"reusing the cached results of {', '.join(cached)}" if cached
           else f"training and evaluating {', '.join(t['envs'])} from scratch")
    return (f"The last `make reproduce` ({how}) took {t['seconds'] / 60:.1f} min on "
            f"{t.get('machine', 'a machine it does not record')} "
            "(`results/reproduce_time.json`).\n")


def tabled_envs(envs=ENVS) -> list[str]:
    return [e for e in envs if (env_dir(e) / "comparison.json").exists()]


def readme_block(text: str, start: str = START, end: str = END) -> str:
    """What a document holds between two markers."""
    return text[text.index(start) + len(start) + 1: text.index(end)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--check", action="store_true")
    args = p.parse_args(argv)
    readme = README.read_text()
    doc = RESULTS_DOC.read_text() if RESULTS_DOC.exists() else ""
    # A fresh clone has no results/: generate from, or check against, the committed copies.
    results = comparisons(root=None if tabled_envs() else COMMITTED)
    blocks = doc_blocks(results)
    if args.check:
        stale = []
        if replace_block(readme, headline(results)) != readme:
            stale.append(str(README))
        if fill_doc(doc, blocks) != doc:
            stale.append(str(RESULTS_DOC))
        if stale:
            print(f"stale results in {' and '.join(stale)}: run "
                  "`python -m experiments.make_table`", file=sys.stderr)
            return 1
        print(f"{README} and {RESULTS_DOC} results are up to date")
        return 0
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "table.md").write_text(full(results))
    COMMITTED.mkdir(parents=True, exist_ok=True)
    tabled = tabled_envs()
    for env in tabled:
        shutil.copy2(env_dir(env) / "comparison.json", COMMITTED / f"{env}.json")
    README.write_text(replace_block(readme, headline(results)))
    doc = fill_doc(doc, blocks)
    line = timing_line(tabled)
    if line is not None and TIME_START in doc:
        doc = replace_block(doc, line, TIME_START, TIME_END)
    RESULTS_DOC.parent.mkdir(parents=True, exist_ok=True)
    RESULTS_DOC.write_text(doc)
    print(f"wrote results/table.md, the {README} table and {RESULTS_DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
