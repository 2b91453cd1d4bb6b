"""The averaging gate: is the AVERAGE of a context's demonstrated goals itself a valid goal?

Usage: python bench/mode_average_gate.py [--tasks retraction packaging] [--contexts 100]
       [--seed 1234] [--quick] [--gin_binding B] [--stem NAME] [--out bench/results]

A task tests multimodality only if averaging its modes fails (docs/design.md, section 3). For
``--contexts`` random contexts (``jax.random.split(key(seed), n)`` through the task's own
``sample_context``; no dataset, no learned model) the task's scripted expert is run, on MuJoCo C,
once per strategy: its final state is that strategy's demonstrated goal. Then

* retraction: the expert's per-context plans of the two strategies are averaged action by action
  (the averaged waypoints and final grasp position; the plans are translations only) and
  replayed from the same settled start: does the tissue touch the tool on the way, and how much
  of it ends past the target plane? The particle-wise average of the two demonstrated goal clouds
  is also checked statically against the tool.
* packaging: each demonstrated goal's coverage (surface samples inside the box's walls and
  below its rim) and yaw error, the expert's success by demonstrated yaw relative to the box,
  and the particle-wise average of the demonstrated goal clouds (one per demonstrated yaw): its
  coverage, its Chamfer to the nearest demonstrated goal next to the demonstrated goals'
  Chamfer to their nearest other demonstrated goal (the spacing of the valid goals), and its
  horizontal spread next to a demonstrated goal's. The box's interior is convex, so an average
  of goals inside it is inside it too: the average's coverage cannot fail; its shape (a pillow
  shrunk toward the box centre) is what the Chamfer and the spread measure. With a pillow size
  per context (``PackagingRanges.pillow_scale``, a range in the default
  ``configs/tasks/packaging.gin``) the expert's results are also reported per size bin.

Both tasks also report "one move" (``one_move``): each demonstration's displacement executed as
the servo executes one plan (``eval.servo.action_sequence`` under the gin configuration's
``ServoConfig``, e.g. a ``carry_height``), then a still action and the task's release: what a
controller that predicted the demonstrated move exactly would reach.

Shares past the plane are reported on the particles and on surface samples of the lattice
(``camera.mesh_samples`` of its surface triangles, subdiv 4), which move in steps finer than one
particle. Writes ``STEM.{json,md}`` (``--stem``, default ``mode_average_gate``; ``--quick``: 2
contexts, ``_quick`` suffix: a smoke run).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.eval.servo import ServoConfig, action_sequence  # noqa: E402
from diffdef_jax.geometry import chamfer  # noqa: E402
from diffdef_jax.sim import tasks  # noqa: E402
from diffdef_jax.sim.backends import Simulator  # noqa: E402
from diffdef_jax.sim.experts import make_expert  # noqa: E402
from diffdef_jax.sim.tasks import retraction as retraction_task  # noqa: E402

# Retraction gate thresholds (issue 14): each demonstrated goal collision-free in >= 95 % of the
# contexts, the average colliding in >= 70 %.
DEMO_FREE_MIN, AVERAGE_HIT_MIN = 0.95, 0.70
# ... and no goal between the modes valid: the share of contexts in which SOME straight-back plan
# of the grid below gets the tissue past the plane without touching the tool is at most this.
MIDDLE_OK_MAX = 0.05
# Straight-back (middle) plans, in tissue diameters: yaw offsets from the tool axis (deg), the
# grasp point's final y, its final height above the start, and a first vertical move (lift).
MIDDLE_YAW_DEG = (0.0, 10.0)
MIDDLE_LAND = (0.5, 0.3, 0.1, -0.1, -0.3)
MIDDLE_HEIGHT = (0.0, 0.3, 0.6, 0.9)
MIDDLE_LIFT = (0.0, 0.5)


def surface_past(scene, particles, ctx) -> np.ndarray:
    """(B,) share of each final tissue's surface samples past its context's plane (in the world:
    ``retraction.world_plane``, which a posed tissue moves)."""
    return np.asarray(retraction_task.surface_past_plane_fraction(
        scene, np.asarray(particles, np.float64), ctx, xp=np), np.float64)


def particles_past(particles, ctx) -> np.ndarray:
    return np.asarray(retraction_task.past_plane_fraction(
        np.asarray(particles, np.float64), ctx, xp=np), np.float64)


def contexts(task, n: int, seed: int):
    keys = jax.random.split(jax.random.key(seed), n)
    ctx = jax.vmap(lambda k: task.sample_context(k))(keys)
    return jax.tree.map(lambda x: np.asarray(x, np.float64), ctx)


def pct(x) -> float:
    return round(100.0 * float(np.mean(x)), 1)


def middle_plans(scene, ctx) -> tuple[list[dict], np.ndarray]:
    """The straight-back plan grid: (labels, actions (M, B, 3, 1, 6)) for the contexts."""
    ty = np.asarray(ctx.tool_yaw, np.float64)
    labels, plans = [], []
    for yoff in MIDDLE_YAW_DEG:
        for sign in ((1.0,) if yoff == 0 else (1.0, -1.0)):
            yaw = ty + sign * np.deg2rad(yoff)
            for land, z, lift in itertools.product(MIDDLE_LAND, MIDDLE_HEIGHT, MIDDLE_LIFT):
                labels.append(dict(yaw_offset_deg=sign * yoff, land=land, height=z, lift=lift))
                plans.append(retraction_task.fold_actions(scene, yaw, land, z, lift, ctx))
    return labels, np.stack(plans)


def one_move(task, sim, start, demos) -> dict:
    """Each strategy's demonstrated displacement (its actions summed) executed as the servo
    executes ONE plan (``eval.servo.action_sequence`` under the gin configuration's
    ``ServoConfig``), then one still action (a next plan with nothing left to do) and the task's
    release: does a controller that predicted the demonstrated move exactly reach the goal?
    Success (task share >= the task's line, no tool contact, stable) and tool contact over the
    contexts whose demonstration succeeded."""
    cfg = ServoConfig().resolved(task)
    rows = {}
    for k, d in enumerate(demos):
        plan = np.asarray(d.actions, np.float32).sum(1)  # (B, G, 6): translations add exactly
        seq = action_sequence(plan, cfg)
        seq = np.concatenate([seq, np.zeros_like(seq[:, :1])], axis=1)
        fin, out = sim.rollout(start, seq)
        if cfg.release_at_end:
            fin = sim.release(fin)
        hit = np.asarray(out.tool_contact).any(1)
        frac = np.asarray(task.task_fraction(sim.scene, fin.particles, start.context, xp=np))
        ok = (frac >= task.success_fraction) & ~hit & ~np.asarray(fin.unstable)
        good = np.asarray(d.success, bool)
        rows[f"strategy_{k}"] = dict(demonstrations=int(good.sum()),
                                     success_pct=pct(ok[good]) if good.any() else None,
                                     contact_pct=pct(hit[good]) if good.any() else None)
    return dict(servo=dict(substeps=cfg.substeps, settle_actions=cfg.settle_actions,
                           carry_height=cfg.carry_height, release=bool(cfg.release_at_end)),
                rows=rows)


def _one_move_md(t: dict) -> list[str]:
    m = t.get("one_move")
    if m is None:
        return []
    sv = m["servo"]
    out = ["One move: each demonstration's displacement executed as the servo executes one plan "
           f"({sv['substeps']} sub-action(s), {sv['settle_actions']} settle action(s), carry "
           f"height {1000 * sv['carry_height']:g} mm), then one still action"
           + (" and the release" if sv["release"] else "") + ", over the contexts "
           "whose demonstration succeeded: the ceiling of a controller that predicts the "
           "demonstrated move exactly.", "",
           "| strategy | demonstrations | one move succeeds | one move touches the tool |",
           "|---|---|---|---|"]
    for k, r in m["rows"].items():
        f = lambda v: "—" if v is None else f"{v} %"  # noqa: E731
        out.append(f"| {k} | {r['demonstrations']} | {f(r['success_pct'])} | "
                   f"{f(r['contact_pct'])} |")
    return out + [""]


def gate_retraction(n: int, seed: int) -> dict:
    task = tasks.get("retraction")
    scene = task.build(None)
    sim = Simulator(scene, "c")
    expert = make_expert(task)
    try:
        ctx = contexts(task, n, seed)
        start = sim.reset(ctx)
        ok = ~np.asarray(start.unstable)
        demos, rows = [], {}
        for k in range(expert.num_strategies):
            r = expert(sim, start, k)
            demos.append(r)
            surf = surface_past(scene, r.final.particles, ctx)
            rows[f"strategy_{k}"] = dict(
                expert_success_pct=pct(r.success),
                collision_free_pct=pct(r.metrics["tool_contact"] == 0),
                particles_past_plane_median_pct=pct(np.median(
                    particles_past(r.final.particles, ctx))),
                surface_past_plane_median_pct=round(100 * float(np.median(surf)), 1),
                success_pct=pct((surf >= task.success_fraction) & (r.metrics["tool_contact"] == 0)),
                unstable=int(np.asarray(r.final.unstable).sum()))
        both = demos[0].success & demos[1].success
        free = [d.metrics["tool_contact"] == 0 for d in demos]
        free_both = free[0] & free[1]
        avg_actions = np.mean([d.actions for d in demos], axis=0).astype(np.float32)
        fin, out = sim.rollout(start, avg_actions)
        hit = avg_hit = np.asarray(out.tool_contact).any(1)
        surf = surface_past(scene, fin.particles, ctx)
        avg_goal = np.mean([np.asarray(d.final.particles) for d in demos], axis=0)
        static_hit = np.asarray(task.tool_contact(scene, avg_goal, ctx, xp=np))
        rows["average"] = dict(
            replay_collides_pct=pct(hit),
            replay_collides_pct_where_both_demos_succeed=pct(hit[both]) if both.any() else None,
            goal_cloud_touches_tool_pct=pct(static_hit),
            particles_past_plane_median_pct=pct(np.median(
                particles_past(fin.particles, ctx))),
            surface_past_plane_median_pct=round(100 * float(np.median(surf)), 1),
            success_pct=pct((surf >= task.success_fraction) & ~hit),
            unstable=int(np.asarray(fin.unstable).sum()))
        labels, plans = middle_plans(scene, ctx)
        middle_ok = np.zeros((len(plans), n), bool)
        for m, acts in enumerate(plans):
            fin, out = sim.rollout(start, acts)
            hit = np.asarray(out.tool_contact).any(1)
            frac = np.asarray(task.task_fraction(scene, fin.particles, ctx, xp=np))
            middle_ok[m] = (frac >= task.success_fraction) & ~hit & ~np.asarray(fin.unstable)
        best = int(middle_ok.mean(1).argmax())
        rows["middle"] = dict(
            plans=len(plans), any_plan_succeeds_pct=pct(middle_ok.any(0)),
            best_plan=labels[best], best_plan_success_pct=pct(middle_ok[best]),
            plans_succeeding_somewhere=int(middle_ok.any(1).sum()))
        demo_free = min(rows["strategy_0"]["collision_free_pct"],
                        rows["strategy_1"]["collision_free_pct"]) / 100
        middle_share = float(middle_ok.any(0).mean())
        by_size = by_diameter(scene, ctx, free, both, avg_hit, middle_ok.any(0))
        return dict(diameter_range_m=list(scene.cfg.context_ranges.diameter), by_diameter=by_size,
            one_move=one_move(task, sim, start, demos),
            task="retraction", contexts=n, seed=seed, stable_at_reset=int(ok.sum()),
            both_demos_succeed_pct=pct(both), both_demos_collision_free_pct=pct(free_both),
            rows=rows,
            gate=dict(demo_collision_free_min=DEMO_FREE_MIN, average_collides_min=AVERAGE_HIT_MIN,
                      middle_succeeds_max=MIDDLE_OK_MAX,
                      demo_collision_free=demo_free,
                      average_collides=rows["average"]["replay_collides_pct"] / 100,
                      middle_succeeds=middle_share,
                      passed=bool(demo_free >= DEMO_FREE_MIN and
                                  rows["average"]["replay_collides_pct"] / 100
                                  >= AVERAGE_HIT_MIN and middle_share <= MIDDLE_OK_MAX)),
            scene=repr(scene.cfg))
    finally:
        sim.close()


def by_diameter(scene, ctx, free, both, avg_hit, middle_any) -> list[dict] | None:
    """The gate's shares per 1 cm bin of the contexts' tissue diameters (None when every
    context has the same diameter: ``RetractionRanges.diameter``)."""
    lo, hi = scene.cfg.context_ranges.diameter
    if hi <= lo:
        return None
    d = np.asarray(ctx.diameter, np.float64)
    edges = np.arange(np.floor(lo * 100), np.ceil(hi * 100) + 1) / 100
    out = []
    for a, b in itertools.pairwise(edges):
        m = (d >= a) & ((d < b) | (b == edges[-1]))
        if not m.any():
            continue
        out.append(dict(diameter_cm=[round(100 * a, 1), round(100 * b, 1)], contexts=int(m.sum()),
                        demos_collision_free_pct=pct(np.minimum(free[0][m].mean(),
                                                                free[1][m].mean())),
                        both_demos_succeed_pct=pct(both[m]), average_collides_pct=pct(avg_hit[m]),
                        straight_back_succeeds_pct=pct(middle_any[m])))
    return out


def gate_packaging(n: int, seed: int) -> dict:
    task = tasks.get("packaging")
    scene = task.build(None)
    sim = Simulator(scene, "c")
    expert = make_expert(task)
    try:
        ctx = contexts(task, n, seed)
        start = sim.reset(ctx)
        demos, rows = [], {}
        for k in range(expert.num_strategies):
            r = expert(sim, start, k)
            demos.append(r)
            cov = r.metrics["coverage"]
            rows[f"strategy_{k}"] = dict(
                expert_success_pct=pct(r.success),
                coverage_median_pct=pct(np.median(cov)), coverage_min_pct=pct(cov.min()),
                yaw_error_median_rad=round(float(np.median(np.abs(r.metrics["yaw_error"]))), 4),
                yaw_error_max_rad=round(float(np.abs(r.metrics["yaw_error"]).max()), 4),
                unstable=int(np.asarray(r.final.unstable).sum()))
        # expert success by demonstrated yaw relative to the box (all strategies pooled)
        rel = np.concatenate([np.asarray(ctx.goal_yaw)[:, k] for k in range(len(demos))])
        ok = np.concatenate([d.success for d in demos])
        cov_all = np.concatenate([d.metrics["coverage"] for d in demos])
        err_all = np.abs(np.concatenate([d.metrics["yaw_error"] for d in demos]))
        edges = np.linspace(-np.pi, np.pi, 9)
        bins = np.clip(np.digitize(rel, edges[1:-1], right=True), 0, 7)
        by_yaw = [dict(rel_yaw_rad=[round(float(edges[b]), 3), round(float(edges[b + 1]), 3)],
                       demos=int((bins == b).sum()), expert_success_pct=pct(ok[bins == b]),
                       coverage_min_pct=pct(cov_all[bins == b].min()),
                       yaw_error_max_rad=round(float(err_all[bins == b].max()), 4))
                  for b in range(8) if (bins == b).any()]
        goals = np.stack([np.asarray(d.final.particles) for d in demos], 1)  # (B, K, P, 3)
        avg = goals.mean(1)
        cov = np.asarray(task.task_fraction(scene, avg, ctx, xp=np))
        per_goal_cov = np.stack([d.metrics["coverage"] for d in demos], 1)  # (B, K)
        K = goals.shape[1]
        ch_avg = np.asarray(chamfer(avg[:, None].astype(np.float32),
                                    goals.astype(np.float32))).min(1)
        pair = np.array(chamfer(goals[:, :, None].astype(np.float32),
                                  goals[:, None].astype(np.float32)))  # (B, K, K)
        pair[:, np.arange(K), np.arange(K)] = np.inf
        spread = lambda p: np.sqrt(((p[..., :2] - p[..., :2].mean(-2, keepdims=True)) ** 2)
                                   .sum(-1).mean(-1))  # rms horizontal radius about the centroid
        all_ok = np.all([d.success for d in demos], 0)
        rows["average"] = dict(
            coverage_median_pct=pct(np.median(cov)), coverage_mean_pct=pct(cov),
            coverage_min_pct=pct(cov.min()),
            success_pct=pct(cov >= task.success_fraction),
            chamfer_to_nearest_demo_median_m2=float(np.median(ch_avg)),
            chamfer_to_nearest_demo_p10_p90_m2=[float(np.percentile(ch_avg, 10)),
                                                float(np.percentile(ch_avg, 90))],
            rms_radius_median_m=round(float(np.median(spread(avg))), 4))
        nearest_other = pair.min(2)  # (B, K)
        rows["demos"] = dict(
            all_demos_succeed_pct=pct(all_ok),
            coverage_mean_pct=pct(per_goal_cov), coverage_min_pct=pct(per_goal_cov.min()),
            chamfer_to_nearest_other_demo_median_m2=float(np.median(nearest_other)),
            chamfer_to_nearest_other_demo_p10_p90_m2=[float(np.percentile(nearest_other, 10)),
                                                      float(np.percentile(nearest_other, 90))],
            rms_radius_median_m=round(float(np.median(spread(goals))), 4))
        scale_rng = scene.cfg.context_ranges.pillow_scale
        by_scale = by_pillow_scale(scale_rng, np.asarray(ctx.pillow_scale), len(demos), rel, ok,
                                   cov_all, err_all)
        return dict(task="packaging", contexts=n, seed=seed, rows=rows, by_relative_yaw=by_yaw,
                    one_move=one_move(task, sim, start, demos),
                    pillow_scale_range=[list(r) for r in scale_rng], by_pillow_scale=by_scale,
                    scene=repr(scene.cfg), expert=repr(expert))
    finally:
        sim.close()


def by_pillow_scale(scale_rng, scale, K, rel, ok, cov, err, width=0.1) -> list[dict] | None:
    """The expert's packaging results per bin of the pillow's scale factors (``width`` wide
    per axis, x by y; None when every context has the reference size): demos pooled over the
    ``K`` strategies (``rel``, ``ok``, ``cov``, ``err``: (K * B,), strategy-major), and the
    success at the yaws the box admits only compressed (relative yaw within 22.5 deg of 45 deg,
    modulo 90 deg)."""
    if all(lo == hi for lo, hi in scale_rng):
        return None
    sc = np.tile(np.asarray(scale, np.float64), (K, 1))  # (K * B, 2), strategy-major like rel
    diag = np.abs(np.mod(rel, np.pi / 2) - np.pi / 4) < np.pi / 8
    edges = [np.linspace(lo, hi, max(1, int(round((hi - lo) / width))) + 1)
             for lo, hi in scale_rng]
    out = []
    for (ax, bx), (ay, by) in itertools.product(*(itertools.pairwise(e) for e in edges)):
        m = ((sc[:, 0] >= ax) & ((sc[:, 0] < bx) | (bx == edges[0][-1]))
             & (sc[:, 1] >= ay) & ((sc[:, 1] < by) | (by == edges[1][-1])))
        if not m.any():
            continue
        md = m & diag
        out.append(dict(scale_x=[round(float(ax), 3), round(float(bx), 3)],
                        scale_y=[round(float(ay), 3), round(float(by), 3)], demos=int(m.sum()),
                        expert_success_pct=pct(ok[m]), diagonal_demos=int(md.sum()),
                        diagonal_success_pct=pct(ok[md]) if md.any() else None,
                        coverage_min_pct=pct(cov[m].min()),
                        yaw_error_max_rad=round(float(err[m].max()), 4)))
    return out


GATES = {"retraction": gate_retraction, "packaging": gate_packaging}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                              capture_output=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def to_md(res: dict) -> str:
    out = ["# Mode-average gate", "",
           "Is the average of a context's demonstrated goals itself a valid goal? Expert goals "
           "(one per strategy) and their average, on MuJoCo C, for random contexts (no learned "
           "model). Retraction success = surface samples past the plane >= 99 % and no tool "
           "contact; packaging success = coverage >= 99 %.", "",
           f"Command: `{res['command']}`  ", f"Commit: {res['commit']}, "
           f"load average at start / end: {res['load_avg_start']} / {res['load_avg_end']}, "
           f"{res['machine']}", ""]
    for t in res["tasks"]:
        out += [f"## {t['task']} ({t['contexts']} contexts, seed {t['seed']}, "
                f"{t['seconds']} s)", ""]
        if "diameter_range_m" in t:
            lo, hi = t["diameter_range_m"]
            out += [f"Tissue diameter per context: uniform in [{100 * lo:g}, {100 * hi:g}] cm "
                    "(RetractionRanges.diameter).", ""]
        if t["task"] == "retraction":
            out += ["| goal | expert success | collision-free | collides | particles past plane "
                    "(median) | surface past plane (median) | success (surface) |",
                    "|---|---|---|---|---|---|---|"]
            for k, r in t["rows"].items():
                if k in ("average", "middle"):
                    continue
                out.append(f"| {k} | {r['expert_success_pct']} % | {r['collision_free_pct']} % | "
                           f"{100 - r['collision_free_pct']:.1f} % | "
                           f"{r['particles_past_plane_median_pct']} % | "
                           f"{r['surface_past_plane_median_pct']} % | {r['success_pct']} % |")
            a = t["rows"]["average"]
            out.append(f"| average (replayed mean plan) | — | "
                       f"{100 - a['replay_collides_pct']:.1f} % "
                       f"| {a['replay_collides_pct']} % | {a['particles_past_plane_median_pct']} % "
                       f"| {a['surface_past_plane_median_pct']} % | {a['success_pct']} % |")
            g = t["gate"]
            mid = t["rows"].get("middle")
            if mid is not None:
                b = mid["best_plan"]
                j = lambda vs: ", ".join(f"{v:g}" for v in vs)  # noqa: E731
                out += ["", f"Straight-back plans ({mid['plans']}: yaw offsets "
                        f"{j(MIDDLE_YAW_DEG)} deg either side of the "
                        f"tool axis, grasp landing at y = {j(MIDDLE_LAND)}"
                        f" D, final height {j(MIDDLE_HEIGHT)} D, first "
                        f"lift {j(MIDDLE_LIFT)} D): some plan succeeds "
                        f"(past the plane, no contact) in **{mid['any_plan_succeeds_pct']} %** of "
                        f"the contexts; {mid['plans_succeeding_somewhere']} plans succeed "
                        f"somewhere; the best (yaw {b['yaw_offset_deg']:g} deg, land "
                        f"{b['land']:g} D, height {b['height']:g} D, lift {b['lift']:g} D) in "
                        f"{mid['best_plan_success_pct']} %."]
            out += ["", f"Both demonstrations succeed in {t['both_demos_succeed_pct']} % of the "
                    f"contexts, both collision-free in {t['both_demos_collision_free_pct']} %. "
                    f"The particle-wise average of the two goal clouds touches the tool in "
                    f"{a['goal_cloud_touches_tool_pct']} %; the replayed mean plan collides in "
                    f"{a['replay_collides_pct_where_both_demos_succeed']} % of the contexts "
                    "where both demonstrations succeed.", "",
                    "**Gate** (each demo collision-free >= "
                    f"{100 * g['demo_collision_free_min']:.0f} %, average colliding >= "
                    f"{100 * g['average_collides_min']:.0f} %"
                    + (f", straight-back plans succeeding in <= "
                       f"{100 * g['middle_succeeds_max']:.0f} % of the contexts"
                       if "middle_succeeds" in g else "") + "): "
                    f"demos {100 * g['demo_collision_free']:.1f} %, average "
                    f"{100 * g['average_collides']:.1f} %"
                    + (f", straight-back {100 * g['middle_succeeds']:.1f} %"
                       if "middle_succeeds" in g else "") + " -> "
                    f"**{'PASSED' if g['passed'] else 'FAILED'}**", ""]
            if t.get("by_diameter"):
                out += ["By tissue diameter (the gate's shares within each bin; demos "
                        "collision-free is the lower of the two strategies'):", "",
                        "| diameter (cm) | contexts | demos collision-free | both demos succeed "
                        "| average collides | straight-back succeeds |",
                        "|---|---|---|---|---|---|"]
                for r in t["by_diameter"]:
                    out.append(f"| {r['diameter_cm'][0]:g}-{r['diameter_cm'][1]:g} | "
                               f"{r['contexts']} | {r['demos_collision_free_pct']} % | "
                               f"{r['both_demos_succeed_pct']} % | {r['average_collides_pct']} % | "
                               f"{r['straight_back_succeeds_pct']} % |")
                out.append("")
        else:
            out += ["Coverage = share of the pillow's surface samples inside the box's walls and "
                    "below its rim. Each strategy k places the pillow at the context's k-th "
                    "demonstrated yaw (uniform over (-pi, pi] relative to the box); yaw error = "
                    "the released pillow's measured long-axis yaw minus the demonstrated one, "
                    "modulo pi.", "",
                    "| goal | expert success | coverage (median) | coverage (min) | "
                    "yaw error median / max (rad) |", "|---|---|---|---|---|"]
            for k, r in t["rows"].items():
                if k.startswith("strategy"):
                    out.append(f"| {k} | {r['expert_success_pct']} % | "
                               f"{r['coverage_median_pct']} % | {r['coverage_min_pct']} % | "
                               f"{r['yaw_error_median_rad']} / {r['yaw_error_max_rad']} |")
            a, d = t["rows"]["average"], t["rows"]["demos"]
            out += [f"| particle-wise average of the {len(t['rows']) - 2} goals | — | "
                    f"{a['coverage_median_pct']} % (mean {a['coverage_mean_pct']} %, >= 99 % in "
                    f"{a['success_pct']} %) | {a['coverage_min_pct']} % | — |", "",
                    f"Every demonstration of a context succeeds in {d['all_demos_succeed_pct']} % "
                    f"of the contexts (demonstrated goals' coverage: mean {d['coverage_mean_pct']} "
                    f"%, min {d['coverage_min_pct']} %).", "",
                    "Expert by demonstrated yaw relative to the box (all strategies pooled):", "",
                    "| relative yaw (rad) | demos | expert success | coverage (min) | "
                    "yaw error max (rad) |", "|---|---|---|---|---|"]
            for b in t["by_relative_yaw"]:
                lo, hi = b["rel_yaw_rad"]
                out.append(f"| ({lo}, {hi}] | {b['demos']} | {b['expert_success_pct']} % | "
                           f"{b['coverage_min_pct']} % | {b['yaw_error_max_rad']} |")
            if t.get("by_pillow_scale"):
                (xl, xh), (yl, yh) = t["pillow_scale_range"]
                out += ["", f"Pillow scale per context (PackagingRanges.pillow_scale): x (long "
                        f"side) uniform in [{xl:g}, {xh:g}], y in [{yl:g}, {yh:g}] of the "
                        "reference. Expert by scale bin (all strategies pooled; 'diagonal': "
                        "relative yaws within 22.5 deg of 45 deg modulo 90 deg, where the box "
                        "admits the reference pillow only compressed):", "",
                        "| scale x | scale y | demos | expert success | diagonal demos | "
                        "diagonal success | coverage (min) | yaw error max (rad) |",
                        "|---|---|---|---|---|---|---|---|"]
                for b in t["by_pillow_scale"]:
                    ds = "—" if b["diagonal_success_pct"] is None else \
                        f"{b['diagonal_success_pct']} %"
                    out.append(f"| {b['scale_x'][0]:g}-{b['scale_x'][1]:g} | "
                               f"{b['scale_y'][0]:g}-{b['scale_y'][1]:g} | {b['demos']} | "
                               f"{b['expert_success_pct']} % | {b['diagonal_demos']} | {ds} | "
                               f"{b['coverage_min_pct']} % | {b['yaw_error_max_rad']} |")
            p10 = lambda x: f"{x[0]:.3g}-{x[1]:.3g}"
            out += ["", "| Chamfer (m², median [10th-90th percentile]) | value |", "|---|---|",
                    f"| average to its nearest demonstrated goal | "
                    f"{a['chamfer_to_nearest_demo_median_m2']:.3g} "
                    f"[{p10(a['chamfer_to_nearest_demo_p10_p90_m2'])}] |",
                    f"| a demonstrated goal to its nearest other demonstrated goal | "
                    f"{d['chamfer_to_nearest_other_demo_median_m2']:.3g} "
                    f"[{p10(d['chamfer_to_nearest_other_demo_p10_p90_m2'])}] |", "",
                    f"RMS horizontal radius about the centroid (median): demonstrated goals "
                    f"{d['rms_radius_median_m']} m, their average {a['rms_radius_median_m']} m.",
                    ""]
        out += _one_move_md(t)
        out += [f"Scene: `{t['scene']}`", ""]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=list(GATES), choices=list(GATES))
    ap.add_argument("--contexts", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1234, help="context seed (not a training seed)")
    ap.add_argument("--gin_file", action="append", default=[],
                    help="extra gin files (default: configs/tasks/<task>.gin)")
    ap.add_argument("--gin_binding", action="append", default=[], help="extra gin bindings")
    ap.add_argument("--quick", action="store_true", help="2 contexts, *_quick output (smoke run)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--stem", default="mode_average_gate", help="output file name stem")
    args = ap.parse_args(argv)
    import gin

    from diffdef_jax import config as config_lib

    config_lib.import_configurables()  # every configurable the task files bind
    n = 2 if args.quick else args.contexts
    res = dict(command="python bench/mode_average_gate.py " + shlex.join(argv or sys.argv[1:]),
               commit=_commit(), machine=f"{platform.processor() or platform.machine()}, "
               f"{os.cpu_count()} cores", load_avg_start=[round(x, 2) for x in os.getloadavg()],
               tasks=[])
    for name in args.tasks:
        gin.clear_config()
        gin.parse_config_files_and_bindings(
            [str(ROOT / "configs" / "tasks" / f"{name}.gin")] + args.gin_file, args.gin_binding)
        t0 = time.perf_counter()
        r = GATES[name](n, args.seed)
        r["seconds"] = round(time.perf_counter() - t0, 1)
        print(json.dumps(r, indent=1), flush=True)
        res["tasks"].append(r)
    res["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    stem = args.stem + ("_quick" if args.quick else "")
    out = Path(args.out)
    write_json(out / f"{stem}.json", res)
    write_text(out / f"{stem}.md", to_md(res))
    print(f"wrote {out / stem}.{{json,md}}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
