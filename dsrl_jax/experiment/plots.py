"""Figures drawn from run folders (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dsrl_jax.experiment.records import read_metrics


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(plt, fig, ax, title: str, out, legend_loc="best", grid=True, title_size=9):
    """The tail every figure shares: title, legend, grid, tight layout, save, close."""
    ax.set_title(title, fontsize=title_size)
    ax.legend(fontsize=7, loc=legend_loc)
    if grid:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return Path(out)


def _seed_grid(rows, seeds, episodes, value) -> np.ndarray:
    """(seeds, episodes) of ``value(row)``; NaN where an episode is missing."""
    grid = np.full((len(seeds), len(episodes)), np.nan)
    for r in rows:
        grid[seeds.index(int(r["seed"])), episodes.index(int(r["episode"]))] = value(r)
    return grid


def _band(ax, episodes, grid, color, label, seeds):
    """Mean over seeds as a line, min-max over seeds as a band."""
    ax.plot(episodes, np.nanmean(grid, axis=0), color=color,
            label=f"{label} (mean of {seeds} seeds)")
    ax.fill_between(episodes, np.nanmin(grid, 0), np.nanmax(grid, 0), color=color, alpha=0.2,
                    label=f"{label} (min-max over seeds)")


def learning_curve(run_dir, out=None) -> Path:
    """Per episode, mean and min-max spread over seeds of: the evaluation and
    training returns; the training steps below the barrier (safety while it
    learns is a result too); and, where omega is learned, |omega - c|."""
    run_dir = Path(run_dir)
    rows = read_metrics(run_dir)
    seeds = sorted({int(r["seed"]) for r in rows})
    episodes = sorted({int(r["episode"]) for r in rows})
    omega_dist = _seed_grid(rows, seeds, episodes, lambda r: r["omega_dist"])
    learned = bool(np.nanmax(omega_dist) > 0)
    plt = _pyplot()
    panels = 3 if learned else 2
    fig, axes = plt.subplots(panels, 1, figsize=(6, 2.2 + 1.8 * panels), dpi=120, sharex=True)
    ax = axes[0]
    for col, label, color in (("eval_return", "deterministic policy", "C0"),
                              ("return", "exploring policy", "C1")):
        _band(ax, episodes, _seed_grid(rows, seeds, episodes, lambda r, c=col: r[c]), color,
              label, len(seeds))
    ax.set_ylabel("episode return")
    ax.set_title(f"Learning curve: {run_dir.name}")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    ax = axes[1]
    _band(ax, episodes, _seed_grid(rows, seeds, episodes, lambda r: r["violations"]), "C3",
          "training steps with h < 0", len(seeds))
    ax.set_ylabel("violating steps")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)
    if learned:
        ax = axes[2]
        _band(ax, episodes, omega_dist, "C2", "|omega - c| after the episode", len(seeds))
        ax.set_ylabel("|omega - c|")
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("episode")
    fig.tight_layout()
    out = Path(out) if out else run_dir / "learning_curve.png"
    fig.savefig(out)
    plt.close(fig)
    return out


def _draw_obstacles(ax, env):
    import matplotlib.patches as mpatches

    for i, (cx, cy, r) in enumerate(env.config.obstacles):
        ax.add_patch(mpatches.Circle((cx, cy), r, color="0.35", alpha=0.5,
                                     label="obstacle (unsafe set)" if i == 0 else None))
    gx, gy = env.config.goal
    ax.add_patch(mpatches.Circle((gx, gy), env.config.goal_tolerance, fill=False, ls="--",
                                 color="green", label="goal tolerance"))


def _framed(states: np.ndarray, lo: np.ndarray, hi: np.ndarray, label: str):
    """Positions outside the scene box set to NaN (so the frame stays on the
    scene, not on an early policy that flies away), and the label says so."""
    pos = np.array(states[:, : lo.shape[0]], dtype=float)
    outside = np.any((pos < lo) | (pos > hi), axis=1)
    pos[outside] = np.nan
    return pos, (f"{label} (leaves the frame)" if outside.any() else label)


def trajectories_2d(env, trajectories: dict, title: str, out, violations: dict | None = None):
    """Planar paths (label -> (T+1, n) states) with obstacles, start and goal, to scale.

    Points where a barrier is violated (h < 0) are marked with red crosses.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 5.2), dpi=120)
    _draw_obstacles(ax, env)
    start = np.asarray(env.config.start)
    points = [start[:2], np.asarray(env.config.goal)]
    points += [np.array([cx, cy]) + d for cx, cy, r in env.config.obstacles
               for d in (np.array([r, r]), np.array([-r, -r]))]
    lo, hi = np.min(points, axis=0) - 1.5, np.max(points, axis=0) + 1.5
    marked = False
    for i, (label, states) in enumerate(trajectories.items()):
        pos, shown = _framed(np.asarray(states), lo, hi, label)
        ax.plot(pos[:, 0], pos[:, 1], color=f"C{i}", lw=1.6, label=shown)
        if violations is not None and label in violations:
            bad = np.asarray(violations[label])
            if bad.any():
                ax.plot(pos[bad, 0], pos[bad, 1], "x", color="red", ms=5,
                        label=None if marked else "violation (h < 0)")
                marked = True
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.plot(start[0], start[1], "ko", label="start")
    ax.plot(*env.config.goal, "g*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x position (m)")
    ax.set_ylabel("y position (m)")
    return _finish(plt, fig, ax, title, out, "best")


def trajectories_cone(env, trajectories: dict, title: str, out):
    """3D quadcopter paths inside the glide-slope cone surface, to scale."""
    plt = _pyplot()
    fig = plt.figure(figsize=(6, 5.2), dpi=120)
    ax = fig.add_subplot(projection="3d")
    delta = env.config.cone_half_angle
    start = np.asarray(env.config.start)
    apex = np.asarray(env.config.apex)
    z_top = start[2] + 1.0 - apex[2]  # cone height drawn, above its apex
    reach = z_top * np.tan(delta) + 0.5
    lo = np.array([apex[0] - reach, apex[1] - reach, apex[2] - 0.5])
    hi = np.array([apex[0] + reach, apex[1] + reach, apex[2] + z_top])
    zz, tt = np.meshgrid(np.linspace(0, z_top, 30), np.linspace(0, 2 * np.pi, 60))
    rr = zz * np.tan(delta)
    gx, gy, gz = env.config.goal
    ax.plot_surface(apex[0] + rr * np.cos(tt), apex[1] + rr * np.sin(tt), apex[2] + zz,
                    color="0.6", alpha=0.18, linewidth=0)
    cone_label = f"glide-slope cone (δ = {np.degrees(delta):.0f}°)"
    ax.plot([], [], color="0.6", lw=6, alpha=0.4, label=cone_label)
    marked = False
    for i, (label, states) in enumerate(trajectories.items()):
        s = np.asarray(states)
        pos, shown = _framed(s, lo, hi, label)
        ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color=f"C{i}", lw=1.6, label=shown)
        h = np.asarray(jax.vmap(env.barriers)(jnp.asarray(s, jnp.float32)))[:, 0]
        bad = (h < 0) & ~np.isnan(pos[:, 0])
        if bad.any():
            ax.scatter(pos[bad, 0], pos[bad, 1], pos[bad, 2], color="red", marker="x", s=12,
                       label=None if marked else "violation (outside cone)")
            marked = True
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.scatter([start[0]], [start[1]], [start[2]], color="k", label="start")
    ax.scatter([gx], [gy], [gz], color="green", marker="*", s=80, label="landing site (goal)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("altitude z (m)")
    return _finish(plt, fig, ax, title, out, "upper left", grid=False)


def violation_vs_shift(curves: dict, rho: float, title: str, out):
    """Violation rate against shift size (label -> (sizes, rates, stds))."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.8), dpi=120)
    for i, (label, (sizes, rates, stds)) in enumerate(curves.items()):
        sizes, rates, stds = map(np.asarray, (sizes, rates, stds))
        ax.plot(sizes, rates, "o-", color=f"C{i}", label=label)
        ax.fill_between(sizes, np.clip(rates - stds, 0, 1), np.clip(rates + stds, 0, 1),
                        color=f"C{i}", alpha=0.15)
    ax.axvline(rho, color="k", ls=":", label="ambiguity radius ρ")
    ax.set_xlabel("shift of the disturbance mean, worst direction (units of ω)")
    ax.set_ylabel("violation rate (episodes)")
    ax.set_ylim(-0.03, 1.03)
    return _finish(plt, fig, ax, title, out)


def omega_path(omegas, centre, radius, title: str, out, dims=(0, 1)):
    """The learned ω per episode (seeds, episodes, n) projected on two components."""
    import matplotlib.patches as mpatches

    plt = _pyplot()
    omegas = np.asarray(omegas)
    fig, ax = plt.subplots(figsize=(4.8, 4.8), dpi=120)
    c = np.asarray(centre)[list(dims)]
    ax.add_patch(mpatches.Circle(c, radius, fill=False, color="k", label="ball boundary ρ_d"))
    for s in range(omegas.shape[0]):
        path = omegas[s][:, list(dims)]
        ax.plot(path[:, 0], path[:, 1], ".-", ms=3, lw=0.8, color=f"C{s}", label=f"seed {s}")
        ax.plot(*path[0], "o", color=f"C{s}")
        ax.plot(*path[-1], "s", color=f"C{s}")
    ax.plot(*c, "k+", ms=10, label="prior mean (centre)")
    ax.set_aspect("equal")
    ax.set_xlim(c[0] - 1.3 * radius, c[0] + 1.3 * radius)
    ax.set_ylim(c[1] - 1.3 * radius, c[1] + 1.3 * radius)
    ax.set_xlabel(f"ω component {dims[0]} (m/s)")
    ax.set_ylabel(f"ω component {dims[1]} (m/s)")
    return _finish(plt, fig, ax, title, out, "lower left")


def sweep_figure(result: dict, out) -> Path:
    """A grid sweep (``experiment.grid``): per swept name, violation rate (top)
    and success rate (bottom) against its values, one line per evaluation
    shift. Each point is the mean over seeds of one grid point; the line
    joins the mean over the grid's other names at each value."""
    plt = _pyplot()
    names, shifts = list(result["grid"]), result["shifts"]
    fig, axes = plt.subplots(2, len(names), figsize=(4.2 * len(names), 6.0), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for col, name in enumerate(names):
        values = result["grid"][name]
        for row, metric in enumerate(("violation_rate", "success_rate")):
            ax = axes[row, col]
            for i, shift in enumerate(shifts):
                color = colors[i % len(colors)]
                at = [[p["eval"][shift][metric]["mean"] for p in result["points"]
                       if p["values"][name] == v] for v in values]
                for v, ys in zip(values, at, strict=True):
                    ax.scatter([v] * len(ys), ys, color=color, s=12, alpha=0.5)
                ax.plot(values, [np.mean(ys) for ys in at], color=color, marker="o",
                        label=shift)
            ax.set_xlabel(name)
            ax.set_ylabel(metric.replace("_", " "))
            ax.set_ylim(-0.05, 1.05)
            ax.grid(alpha=0.3)
            if row == 0 and col == 0:
                ax.legend(fontsize=7, title="shift", title_fontsize=7)
    fig.suptitle(f"{result['env']}, shield {result['shield']}: {len(result['points'])} grid "
                 f"points x {result['seeds']} seeds", fontsize=9)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return Path(out)


TARGETS_TITLE = ("Per shield mode: ▲ trained as <mode>, deployed behind robust; ● trained "
                 "and deployed behind one shield")


def targets_figure(panels: list[dict], out, title: str = TARGETS_TITLE) -> Path:
    """Violations against success per shield mode, one panel per env, with the
    targets' corner shaded. ``panels``: dicts with ``env``, ``adversary``, the
    ``success_floor`` and ``violation_ceiling`` of the targets, and ``points``
    (``mode``, ``success``, ``violation``, ``deployed``). The violation axis is
    linear below the ceiling and logarithmic above it, so the corner is visible;
    points that coincide are spread sideways by a marker's width."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(3.0 * len(panels) + 1.8, 3.6), dpi=120,
                             squeeze=False)
    modes = list(dict.fromkeys(p["mode"] for panel in panels for p in panel["points"]))
    for ax, panel in zip(axes[0], panels, strict=True):
        floor, ceiling = panel["success_floor"], panel["violation_ceiling"]
        ax.fill_between([floor, 1.04], -0.005, ceiling, color="C2", alpha=0.2, lw=0,
                        label="meets the targets here")
        seen: dict = {}
        for p in panel["points"]:
            spot = (round(p["success"], 2), round(p["violation"], 3))
            shift = 0.015 * seen.get(spot, 0)
            seen[spot] = seen.get(spot, 0) + 1
            ax.plot(p["success"] + shift, p["violation"], "^" if p["deployed"] else "o",
                    color=f"C{modes.index(p['mode']) % 10}", ms=6, ls="none",
                    label=p["mode"])
        ax.set_yscale("symlog", linthresh=ceiling, linscale=0.6)
        ax.set_xlim(-0.02, 1.06)
        ax.set_ylim(-0.005, 1.05)
        ax.set_xlabel("success rate under the shift")
        ax.set_title(f"{panel['env']} ({panel['adversary']})", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("violation rate, pooled over seeds")
    widest = max(axes[0], key=lambda ax: len(ax.get_legend_handles_labels()[1]))
    fig.legend(*widest.get_legend_handles_labels(), fontsize=7, loc="center right")
    fig.suptitle(title, fontsize=8)
    fig.tight_layout(rect=(0, 0, 0.86, 1))
    fig.savefig(out)
    plt.close(fig)
    return Path(out)
