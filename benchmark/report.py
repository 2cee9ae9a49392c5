"""The paper's tables and plots from a runs folder: reads every summary.json (and the TensorBoard events beside it)
under RUNS and writes report.md, report.json and PNG plots.

    python benchmark/report.py runs/paper-confounded            # -> runs/paper-confounded/report/
    python benchmark/report.py runs/equal-hp results/equal_hp/runs --out results/equal_hp --keep-runs

The second form adds the runs kept by an earlier report (--keep-runs copies what the report reads of each run, a few
hundred kB, into OUT/runs), so that a sweep spread over several machines or sessions, each with an empty runs/, is
reported whole; `cp -r results/equal_hp/runs/. runs/` also lets the sweep skip them. Where an earlier sweep's runs
were not kept, `--scores-from OLD/report.json` pools its per-seed scores into the tables (not the figures), and the
seeds table says which seeds came from where.

Tables: method x env, mean +- standard error over seeds of each run's mean evaluation return, clean and confounded
(paper Tables 1-2 or the appendix tables, by how the runs were trained); the interquartile mean over seeds with a
95% stratified-bootstrap confidence interval (Agarwal et al. 2021, rliable's method); the seeds and budget of each
cell; cells resting on fewer than 2 seeds are marked *; the sensitivity sweeps' returns at each noise scale.
Plots: learning curves with standard-error bands (training return, periodic clean and confounded evaluation: paper
Fig. 3) and the sensitivity curves over noise scales (Fig. 4; and over the ma horizon or replace probability where
swept).
"""
import argparse
import contextlib
import json
import re
import shutil
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

SWEEPS = {"sweep": ("confounder_std", "confounder std"), "sweep_horizon": ("confounder_horizon", "ma horizon H"),
          "sweep_prob": ("confounder_prob", "replace probability alpha")}


def sweep_png(field):
    """The file name of a sensitivity plot, named in the report's table too."""
    return f"sensitivity_{field.removeprefix('confounder_')}.png"


def method_name(summary):
    return summary["args"]["exp_name"].removesuffix("_continuous_action")


def load_runs(*folders, seeds=None):
    """The finished runs (summary.json with an eval) under the folders, of the given seeds only where seeds is given;
    a run found again (the same method, env and seed: a kept copy of one still in runs/) is taken from the first
    folder that has it."""
    runs, seen = [], set()
    for folder in folders:
        for path in sorted(Path(folder).rglob("summary.json")):
            summary = json.loads(path.read_text())
            run = {"dir": path.parent, "method": method_name(summary), "env": summary["args"]["env_id"],
                   "seed": summary["args"]["seed"], "summary": summary}
            if seeds is not None and run["seed"] not in seeds:
                continue
            if "eval" in summary and (key := (run["method"], run["env"], run["seed"])) not in seen:
                seen.add(key)
                runs.append(run)
    return runs


def scores_from(reports, have, seeds=None):
    """Stand-ins for runs that were not kept: each seed of each cell of earlier reports' report.json that no run
    has (have: the runs' (method, env, seed)), as a run whose summary holds that seed's clean and confounded scores
    only, marked with the report it came from, so that cells() pools it with the runs; of the given seeds only
    where seeds is given. A cell of several budgets or training confounders cannot say which seed had which and is
    refused (ValueError)."""
    out, have = [], set(have)
    for path in reports:
        for key, cell in json.loads(Path(path).read_text()).items():
            method, env = key.split("|")
            if len(cell["steps"]) != 1 or len(cell["train_confounder"]) != 1:
                raise ValueError(f"{path}: cell {key} mixes budgets or training confounders, so its seeds' scores "
                                 "cannot be told apart")
            for i, seed in enumerate(cell["seeds"]):
                if (method, env, seed) in have or (seeds is not None and seed not in seeds):
                    continue
                have.add((method, env, seed))
                ev = {name: {"mean": cell[name]["scores"][i]} for name in ("clean", "confounded")}
                ev["train_confounder"] = json.loads(cell["train_confounder"][0])
                out.append({"dir": None, "method": method, "env": env, "seed": seed, "from_report": str(path),
                            "summary": {"global_step": cell["steps"][0], "eval": ev}})
    return out


def keep_runs(runs, dest):
    """Copies each run's summary.json and TensorBoard events (kilobytes; its checkpoints are gone once it finished)
    to dest/RUN_NAME: what the report reads, so that it can be rebuilt, and the sweep resumed, where runs/ is lost
    (cp -r dest/. runs/ brings the runs back as done)."""
    for run in runs:
        target = Path(dest) / run["summary"]["args"]["run_name"]
        if target.resolve() == run["dir"].resolve():
            continue
        target.mkdir(parents=True, exist_ok=True)
        for f in [run["dir"] / "summary.json", *run["dir"].glob("events.out.tfevents.*")]:
            shutil.copy2(f, target / f.name)


def mean_se(values):
    values = np.asarray(values, dtype=float)
    se = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else float("nan")
    return float(values.mean()), float(se)


REPS = 2000  # bootstrap resamples; a fixed seed makes the report reproducible


@contextlib.contextmanager
def global_rng_seeded(seed):
    """numpy's global RNG seeded for a block, then put back as it was. rliable 1.2's StratifiedBootstrap draws its
    resampled indices with np.random.choice (rliable/library.py, update_indices), not from the random_state it is
    given, so without this its intervals differ from run to run."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _interval(values, aggregate, reps=REPS, seed=0):
    """An aggregate of the seeds' scores and its 95% percentile stratified-bootstrap interval, by rliable (Agarwal et
    al. 2021; one task: the stratified bootstrap resamples the seeds)."""
    from rliable import library as rly

    scores = {"x": np.asarray(values, dtype=float).reshape(-1, 1)}  # (runs, tasks)
    with warnings.catch_warnings(), global_rng_seeded(seed):  # arch's notice about its future default generator
        warnings.simplefilter("ignore", FutureWarning)
        point, ci = rly.get_interval_estimates(scores, lambda x: np.array([aggregate(x)]), reps=reps,
                                               random_state=np.random.RandomState(seed))
    return float(point["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0])


def iqm_ci(values, reps=REPS, seed=0):
    """Interquartile mean over seeds (rliable's aggregate_iqm) with its 95% stratified-bootstrap interval."""
    from rliable import metrics

    return _interval(values, metrics.aggregate_iqm, reps, seed)


def mean_ci(values, reps=REPS, seed=0):
    """Mean over seeds with its 95% bootstrap interval (rliable), for quantities such as lambda that may be negative."""
    from rliable import metrics

    return _interval(values, metrics.aggregate_mean, reps, seed)


def improvement(x, y, reps=REPS, seed=0):
    """rliable's probability of improvement P(X > Y) of method X over Y on one task (Mann-Whitney U statistic over
    their seeds) and its 95% bootstrap interval."""
    from rliable import library as rly
    from rliable import metrics

    pair = {"x,y": (np.asarray(x, dtype=float).reshape(-1, 1), np.asarray(y, dtype=float).reshape(-1, 1))}
    with warnings.catch_warnings(), global_rng_seeded(seed):
        warnings.simplefilter("ignore", FutureWarning)
        point, ci = rly.get_interval_estimates(pair, metrics.probability_of_improvement, reps=reps,
                                               random_state=np.random.RandomState(seed))
    ci = np.ravel(ci["x,y"])  # rliable returns (1,)-shaped arrays for one task
    return np.ravel(point["x,y"]).item(), ci[0].item(), ci[1].item()


def paired_difference(x, y, reps=REPS, seed=0):
    """Mean of the per-seed differences y - x (runs paired by seed) and its 95% percentile bootstrap interval (arch's
    IIDBootstrap, which rliable uses underneath)."""
    from arch.bootstrap import IIDBootstrap

    d = np.asarray(y, dtype=float) - np.asarray(x, dtype=float)
    boot = IIDBootstrap(d, seed=np.random.default_rng(seed))
    lo, hi = boot.conf_int(np.mean, reps=reps, method="percentile")[:, 0]
    return float(d.mean()), float(lo), float(hi)


def parity_markdown(table_cells, a="fp32", b="bf16", reps=REPS):
    """For every method X_a with an X_b beside it on the same env: both means and the paired difference b - a over
    the seeds the two share, with its bootstrap interval, clean evaluation and the last periodic curve point."""
    rows = []
    for (m, e), c in table_cells.items():
        other = table_cells.get((m.removesuffix(f"_{a}") + f"_{b}", e))
        if not m.endswith(f"_{a}") or other is None:
            continue
        shared = sorted(set(c["seeds"]) & set(other["seeds"]))
        if len(shared) < 2:
            continue
        pick = lambda cell: [s for seed, s in zip(cell["seeds"], cell["clean"]["scores"]) if seed in shared]  # noqa: E731
        x, y = pick(c), pick(other)
        d, lo, hi = paired_difference(x, y, reps)
        (mx, sx), (my, sy) = mean_se(x), mean_se(y)
        verdict = "no difference resolved" if lo <= 0 <= hi else ("higher" if lo > 0 else "lower") + f" with {b}"
        if len(shared) < 5:  # a percentile bootstrap of 2-4 values spans little more than their range
            verdict += f" (n = {len(shared)} < 5: the interval is too narrow to judge by)"
        rows.append(f"| {m.removesuffix(f'_{a}')} | {e} | {len(shared)} | {mx:.1f} ± {sx:.1f} | {my:.1f} ± {sy:.1f} | "
                    f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}] | {verdict} |")
    if not rows:
        return []
    return [f"## {a} against {b}", "",
            f"Clean evaluation return; the difference {b} - {a} is the mean over seeds of each seed's pair (same seed:",
            "same initial weights and random phase) with a 95% percentile bootstrap interval.", "",
            f"| method | env | seeds | {a} | {b} | {b} - {a} [95% CI] | |", "|---|---|---|---|---|---|---|", *rows, ""]


def cells(runs, reps=REPS):
    """(method, env) -> the numbers of every table cell; intervals from reps bootstrap resamples."""
    groups = defaultdict(list)
    for r in runs:
        groups[(r["method"], r["env"])].append(r)
    out = {}
    for key, group in sorted(groups.items()):
        group.sort(key=lambda r: r["seed"])
        cell = {"seeds": [r["seed"] for r in group], "steps": sorted({r["summary"]["global_step"] for r in group}),
                "train_confounder": sorted({json.dumps(r["summary"]["eval"].get("train_confounder", {}))
                                            for r in group})}
        if prior := {str(r["seed"]): r["from_report"] for r in group if "from_report" in r}:
            cell["scores_from"] = prior  # seed -> the earlier report.json its scores came from (no run kept)
        for name in ("clean", "confounded"):
            scores = [r["summary"]["eval"][name]["mean"] for r in group]
            mean, se = mean_se(scores)
            value, lo, hi = iqm_ci(scores, reps)
            cell[name] = {"scores": scores, "mean": mean, "se": se, "iqm": value, "iqm_ci": [lo, hi]}
        for sweep, (field, _) in SWEEPS.items():
            if any(r["summary"]["eval"].get(sweep) for r in group):
                cell[sweep] = sweep_cell(group, sweep, field)
        if all("lq" in r["summary"] for r in group):
            cell["lq"] = lq_cell([r["summary"] for r in group], reps)
        out[key] = cell
    return out


def sweep_cell(group, key, field):
    """The sensitivity sweep of a cell (Fig. 4): for each evaluated value of field (the confounder's std, ma horizon or
    replace probability), the seeds' mean evaluation returns, their mean and standard error."""
    points = defaultdict(list)
    for r in group:
        for p in r["summary"]["eval"].get(key, []):
            points[p[field]].append(p["mean"])
    return [{"value": v, "scores": s, **dict(zip(("mean", "se"), mean_se(s)))} for v, s in sorted(points.items())]


def sweep_markdown(table_cells):
    lines = []
    for key, (field, label) in SWEEPS.items():
        rows = {me: c[key] for me, c in table_cells.items() if key in c}
        if not rows:
            continue
        values = sorted({p["value"] for points in rows.values() for p in points})
        lines += [f"## Sensitivity to the evaluation {label}", "",
                  f"Evaluation return at each {label} (the paper's Fig. 4; plot: {sweep_png(field)}), mean +- "
                  "standard error over seeds.", "",
                  "| method | env | " + " | ".join(f"{v:g}" for v in values) + " |", "|---|---|" + "---|" * len(values)]
        for (m, e), points in rows.items():
            by_value = {p["value"]: p for p in points}
            lines.append(f"| {m} | {e} | " + " | ".join(
                f"{by_value[v]['mean']:.1f} ± {by_value[v]['se']:.1f}" if v in by_value else "" for v in values) + " |")
        lines.append("")
    return lines


def lq_cell(summaries, reps=REPS):
    """A ConfoundedLQ-v0 cell: per seed k_hat, k_critic, k_obs, lambda (actor and critic), the returns and their
    closed forms; the mean (+- s.e.) and the IQM of each, with 95% bootstrap intervals for lambda (rliable); how
    many seeds ended with a gain that does not stabilise the system (|1 - k_hat| >= 1: learning diverged there);
    and lambda's median over seeds at each periodic evaluation (to see whether it has converged)."""
    lq = [s["lq"] for s in summaries]
    out = {"unstable": sum(abs(1.0 - x["k_hat"] * x["beta"]) >= 1.0 for x in lq)}
    for key in ("k_hat", "k_critic", "k_obs", "lambda", "lambda_critic"):
        values = [x[key] for x in lq if x.get(key) is not None]
        out[key] = {"values": values}
        if values and all(np.isfinite(values)):
            mean, se = mean_se(values)
            out[key] |= {"mean": mean, "se": se}
            if key.startswith("lambda"):
                out[key] |= {"ci": list(mean_ci(values, reps)[1:]), "iqm": list(iqm_ci(values, reps))}
    for case in ("clean", "rho", "minus_rho"):  # medians: one diverged seed's return is astronomically negative
        out[case] = {k: float(np.nanmedian([x["eval"][case][k] for x in lq])) for k in ("mean", "closed_form")}
    steps = sorted({p["step"] for s in summaries for p in s["eval"].get("periodic", []) if "lambda" in p})
    out["periodic"] = [{"step": step, **{key: float(np.median(v)) for key in ("k_hat", "k_critic", "lambda")
                                         if (v := [p[key] for s in summaries for p in s["eval"]["periodic"]
                                                   if p["step"] == step and p.get(key) is not None])}}
                       for step in steps]
    return out


def lq_markdown(table_cells):
    """The confounding index table of the ConfoundedLQ-v0 cells (the known-answer environment)."""
    lq_cells = {m: c for (m, e), c in table_cells.items() if "lq" in c}
    if not lq_cells:
        return []
    nan = float("nan")

    def interval(d, key="ci"):
        if key not in d:
            return "n/a"
        point, (lo, hi) = (d["mean"], d["ci"]) if key == "ci" else (d["iqm"][0], d["iqm"][1:])
        return f"{point:.2f} [{lo:.2f}, {hi:.2f}]"

    lines = ["## ConfoundedLQ-v0: where the bias sits", "",
             "k_hat: minus the slope of the deterministic action over states in [-1, 1] (for an agent with --history, "
             "along clean rollouts: the summary's lq.gain_source); k_critic: the same for the "
             "critic's greedy action argmax_a min(Q1, Q2)(s, a); k_do = 1; k_obs = 1 + c, c the slope of u on s in "
             "each run's last 5000 training steps. lambda = (k - k_do) / (k_obs - k_do): 0 deconfounded, 1 "
             "confounded; mean and IQM over seeds, each with a 95% bootstrap interval (rliable). unstable: seeds "
             "whose final gain does not stabilise the system (|1 - k_hat| >= 1). Returns: the median over seeds, "
             "the closed form of each seed's gain k_hat (median) in brackets.", "",
             "| cell | seeds | unstable | steps | k_obs | k_hat | k_critic | lambda, mean [95% CI] | lambda, IQM [95% CI] "
             "| lambda_critic, IQM [95% CI] | return clean | at rho | at -rho |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m, c in lq_cells.items():
        q = c["lq"]
        returns = [f"{q[k]['mean']:.2f} ({q[k]['closed_form']:.2f})" for k in ("clean", "rho", "minus_rho")]
        gains = [f"{q[k].get('mean', nan):.2f} ± {q[k].get('se', nan):.2f}" for k in ("k_hat", "k_critic")]
        if abs(q["k_obs"].get("mean", nan) - 1.0) < 0.1:  # k_obs = k_do: nothing to deconfound, lambda undefined
            lambdas = ["undefined (k_obs = k_do)"] * 3
        else:
            lambdas = [interval(q["lambda"]), interval(q["lambda"], "iqm"), interval(q["lambda_critic"], "iqm")]
        lines.append(f"| {m} | {len(c['seeds'])} | {q['unstable']} | {fmt_steps(c['steps'])} "
                     f"| {q['k_obs'].get('mean', nan):.2f} | {' | '.join(gains)} | {' | '.join(lambdas)} "
                     f"| {' | '.join(returns)} |")
    lines += ["", "Convergence: lambda, median over seeds, at the last periodic evaluations.", "",
              "| cell | 3rd last | 2nd last | last |", "|---|---|---|---|"]
    for m, c in lq_cells.items():
        if abs(c["lq"]["k_obs"].get("mean", nan) - 1.0) < 0.1:
            continue
        last = c["lq"]["periodic"][-3:]
        lines.append(f"| {m} | " + " | ".join(f"{p['lambda']:.2f} ({p['step'] // 1000}k)" for p in last) + " |")
    return lines + [""]


def improvement_markdown(table_cells, baseline="sac", reps=REPS):
    """rliable's probability of improvement P(method > baseline) on each env, clean and confounded evaluation."""
    lines = []
    for name in ("clean", "confounded"):
        rows = []
        for (m, e), c in table_cells.items():
            base = table_cells.get((baseline, e))
            if m == baseline or base is None or len(c["seeds"]) < 2 or len(base["seeds"]) < 2:
                continue
            p, lo, hi = improvement(c[name]["scores"], base[name]["scores"], reps)
            rows.append(f"| {m} | {e} | {p:.2f} [{lo:.2f}, {hi:.2f}] |")
        if rows:
            lines += [f"## Probability of improvement over {baseline}, evaluation {name}", "",
                      "P(X > Y) over seeds (rliable; 0.5: no difference) with a 95% bootstrap interval.", "",
                      "| method | env | P(method > " + baseline + ") |", "|---|---|---|", *rows, ""]
    return lines


MEMORY_CONFOUNDERS = ("ar1", "episodic")  # the mujoco-map's cells are named {confounder}_{method}


def did(sac_mem, oracle_mem, sac_iid, oracle_iid, weight=1.0):
    """The effect of confounding as a difference-in-differences: (oracle - SAC) under a confounder with memory minus
    (oracle - SAC) under iid noise of the same std, each a difference of seed means. Its 95% interval is Welch's t
    interval for this contrast of four independent means (standard error sqrt(sum s_i^2 / n_i), degrees of freedom
    by Welch-Satterthwaite: Satterthwaite 1946, Welch 1947; runs of different methods share a seed but not a
    trajectory, so the cells are independent), and the smallest effect the runs could detect is (t_0.975 + t_0.80)
    standard errors (two-sided 5% test at 80% power). At 2-5 seeds a cell a percentile bootstrap is too narrow: on
    normal data with no effect (200 simulated sets each) its 95% interval held the true effect 78% of the time at 2
    seeds a cell, 85% at 3 and 90% at 5, Welch's 98%, 96% and 96%. Returns (effect, lo, hi, detectable); a cell with
    fewer than 2 seeds has no variance, so no interval (nan). ``weight`` scales the second gap (the contrast
    gap_mem - weight gap_iid; 0: the first gap alone)."""
    from scipy import stats

    arrays = [np.asarray(x, dtype=float) for x in (sac_mem, oracle_mem, sac_iid, oracle_iid)]
    d = float((arrays[1].mean() - arrays[0].mean()) - weight * (arrays[3].mean() - arrays[2].mean()))
    if min(len(x) for x in arrays) < 2:
        return d, float("nan"), float("nan"), float("nan")
    scale = np.array([1.0, 1.0, weight**2, weight**2])
    v = scale * np.array([x.var(ddof=1) / len(x) for x in arrays])  # each term's squared standard error
    se = float(np.sqrt(v.sum()))
    if se == 0.0:  # every run of every cell equal: the effect is known exactly
        return d, d, d, 0.0
    df = v.sum() ** 2 / sum(vi**2 / (len(x) - 1) for vi, x in zip(v, arrays))
    half = float(stats.t.ppf(0.975, df)) * se
    return d, d - half, d + half, float(stats.t.ppf(0.975, df) + stats.t.ppf(0.80, df)) * se


def contrast_cells(d, lo, hi, mde, above, below):
    """A contrast's last cells in a report row, from ``did``'s (d, lo, hi, detectable): the estimate with its interval,
    the detectable effect and the verdict (``above`` where the interval is above 0, ``below`` where it is below);
    did() gives no interval where a cell has one seed."""
    if np.isnan(lo):
        return f"{d:+.2f} (no interval) | n/a | a cell with one seed: a pilot, not resolved"
    verdict = "not resolved" if lo <= 0 <= hi else (above if lo > 0 else below)
    return f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}] | {mde:.2f} | {verdict}"


def did_row(first, n, sac, other, sac_iid, other_iid, name):
    """The cells of one difference-in-differences row, evaluation n: (other - SAC) under memory noise minus the same
    under iid, its Welch interval, what the seeds could detect and the verdict ("{name} gains more" where it
    resolves above 0)."""
    d, lo, hi, mde = did(sac[n]["scores"], other[n]["scores"], sac_iid[n]["scores"], other_iid[n]["scores"])
    gap, gap_iid = other[n]["mean"] - sac[n]["mean"], other_iid[n]["mean"] - sac_iid[n]["mean"]
    seeds = f"{len(sac['seeds'])}/{len(other['seeds'])}, iid {len(sac_iid['seeds'])}/{len(other_iid['seeds'])}"
    return (f"| {first} | {n} | {seeds} | {gap:+.2f} | {gap_iid:+.2f} | "
            f"{contrast_cells(d, lo, hi, mde, f'{name} gains more', 'SAC gains more')} |")


DID_HOW = ("each the mean over seeds of its runs' mean evaluation return; the effect = the gap under the memory "
           "confounder minus the gap under iid noise of the same std. 95% Welch t interval over the four cells' seeds "
           "(independent cells, Welch-Satterthwaite degrees of freedom); detectable: the smallest effect these seeds "
           "would detect ((t_0.975 + t_0.80) standard errors: 5% test, 80% power).")


DID_COLUMNS = ["gap", "gap under iid", "effect [95% CI]", "detectable", ""]


def scaled_row(sac, oracle, small, small_oracle, n="clean"):
    """The residual-share account's test (docs/results.md, Reacher): if the clean cost of noise the critic cannot see
    is linear in its variance, the oracle's lead over SAC under iid noise of std s is (s / s_0)^2 times its lead at
    std s_0. The row: the gap at s with its Welch interval, the account's prediction, and the gap less the
    prediction with the interval of ``did`` at that weight."""
    r = (_std(small) / _std(sac)) ** 2
    gap, lo, hi, _ = did(small[n]["scores"], small_oracle[n]["scores"], sac[n]["scores"], oracle[n]["scores"], 0.0)
    d, dlo, dhi, mde = did(small[n]["scores"], small_oracle[n]["scores"], sac[n]["scores"], oracle[n]["scores"], r)
    big = oracle[n]["mean"] - sac[n]["mean"]
    return (f"| {n} | {_std(small):g} / {_std(sac):g} | {len(small['seeds'])}/{len(small_oracle['seeds'])}, "
            f"{len(sac['seeds'])}/{len(oracle['seeds'])} | {gap:+.2f} [{lo:+.2f}, {hi:+.2f}] | {big:+.2f} | {r:.4f} "
            f"| {r * big:+.2f} | {contrast_cells(d, dlo, dhi, mde, 'above the account', 'below the account')} |")


def _std(cell):
    """The training confounder's std of a cell whose runs share one."""
    (std,) = {json.loads(t)["std"] for t in cell["train_confounder"]}
    return std


def pair_row(first, second, cell, ref, n, above, below):
    """A row comparing two cells, evaluation n: cell's mean return less ref's, with the Welch interval of ``did`` at
    weight 0 (the first gap alone) and the verdict (``above`` / ``below``)."""
    d, lo, hi, mde = did(ref[n]["scores"], cell[n]["scores"], ref[n]["scores"], cell[n]["scores"], 0.0)
    return (f"| {first} | {second} | {len(cell['seeds'])}/{len(ref['seeds'])} | {cell[n]['mean']:.2f} "
            f"| {ref[n]['mean']:.2f} | {contrast_cells(d, lo, hi, mde, above, below)} |")


def contrast_row(first, n, b, a, d, c, above, below):
    """A row of the contrast (a - b) - (c - d) of four cells (``did``), evaluation n: the seeds of b/a/d/c, the two
    differences, the interval and the verdict (``above`` / ``below``)."""
    diff, lo, hi, mde = did(b[n]["scores"], a[n]["scores"], d[n]["scores"], c[n]["scores"])
    seeds = "/".join(str(len(x["seeds"])) for x in (b, a, d, c))
    return (f"| {first} | {n} | {seeds} | {a[n]['mean'] - b[n]['mean']:+.2f} | {c[n]['mean'] - d[n]['mean']:+.2f} | "
            f"{contrast_cells(diff, lo, hi, mde, above, below)} |")


def cost_row(c, method, cell, clean_sac):
    """What training under confounder c costs a method, evaluated without noise: its mean return less that of SAC
    trained without noise."""
    return pair_row(c, method, cell, clean_sac, "clean", "above SAC without noise", "below SAC without noise")


# cell setting: its --confounder-ctrl-cost
REFUNDS = {"iidrefund": "nominal", "iidmean": "mean", "iidexpected": "expected"}


def refund_rows(get):
    """What the noise's own control cost does (cells iidrefund_*, the cost charged on the nominal action,
    iidmean_*, the noise's mean cost refunded as a constant, and iidexpected_*, the cost on the nominal action plus
    that constant, its randomness alone refunded, against iid_*, the env's own reward), per refund and
    evaluation: each of SAC and the oracle refunded less the same on the env's cost, and the oracle's lead over SAC
    refunded less its lead on the env's cost (``did`` over the four cells)."""
    sac_iid, oracle_iid = get("iid_sac"), get("iid_oracle")
    rows = []
    for setting, refund in REFUNDS.items():
        sac, oracle = get(f"{setting}_sac"), get(f"{setting}_oracle")
        for n in ("clean", "confounded"):
            for m, refunded, own in (("sac", sac, sac_iid), ("oracle", oracle, oracle_iid)):
                if refunded and own:
                    rows.append(f"| {refund} "
                                + pair_row(m, n, refunded, own, n, "the refund raises it", "the refund lowers it"))
            if sac and oracle and sac_iid and oracle_iid:
                rows.append(contrast_row(f"{refund} | oracle - SAC", n, sac, oracle, sac_iid, oracle_iid,
                                         "the refund raises the lead", "the refund lowers the lead"))
    return rows


# cell setting with --bootstrap-noise: the same setting without it (the oracle's only) and the row's label
BOOTS = {"iidboot": ("iid", "iid, executed (the env's own)"), "iidmeanboot": ("iidmean", "iid, mean refunded"),
         "ar1boot": ("ar1", "ar1, executed (the env's own)"), "ar1margboot": ("ar1", "ar1, u' from the marginal"),
         "episodicboot": ("episodic", "episodic, executed (the env's own)"),
         "episodicmargboot": ("episodic", "episodic, u' from the marginal")}


def boot_rows(get):
    """What --bootstrap-noise does to the oracle (iidboot_oracle on the env's own cost, iidmeanboot_oracle with the
    noise's mean cost refunded, ar1boot_oracle under AR(1) and episodicboot_oracle under the episodic bias on the
    env's own cost), per evaluation: each against the oracle without it under the same noise and cost, and, where
    the four cells are there, three interactions (``did`` over the four cells): the effect with the mean cost paid
    less the effect with it refunded, and the effect under AR(1) and under the episodic bias less the effect under
    iid (which the map's difference-in-differences takes to be 0); and under AR(1) and the episodic bias the
    next noise drawn given u against drawn from the marginal ({c}boot_oracle against {c}margboot_oracle)."""
    rows = []
    for n in ("clean", "confounded"):
        pairs = {boot: (get(f"{boot}_oracle"), get(f"{plain}_oracle")) for boot, (plain, _) in BOOTS.items()}
        for boot, (cell, ref) in pairs.items():
            if cell and ref:
                rows.append(pair_row(BOOTS[boot][1], n, cell, ref, n, "the noisy bootstrap raises it",
                                     "the noisy bootstrap lowers it"))
        for first, second, name, above, below in (
                ("iidboot", "iidmeanboot", "paid less refunded", "it does better with the mean paid",
                 "it does worse with the mean paid"),
                ("ar1boot", "iidboot", "AR(1) less iid", "it does better under AR(1)", "it does worse under AR(1)"),
                ("episodicboot", "iidboot", "episodic less iid", "it does better under the episodic bias",
                 "it does worse under the episodic bias")):
            (a, b), (c, d) = pairs[first], pairs[second]
            if a and b and c and d:
                rows.append(contrast_row(name, n, b, a, d, c, above, below))
        for c in ("ar1", "episodic"):
            if (given := pairs[f"{c}boot"][0]) and (marginal := pairs[f"{c}margboot"][0]):
                rows.append(pair_row(f"{c}, u' given u against from the marginal", n, given, marginal, n,
                                     "the draw given u raises it", "the draw given u lowers it"))
    return rows


COST_HOW = ("Each the mean over seeds of its runs' mean clean evaluation return: a method trained under the noise "
            "(std 0.5) against SAC trained without it (cell none_sac), the same budget and seeds. 95% Welch t interval; "
            "detectable: the smallest difference these seeds would detect (5% test, 80% power).")
COST_COLUMNS = ["trained under", "method", "seeds (method/without noise)", "clean", "SAC without noise, clean",
                "difference [95% CI]", "detectable", ""]

REFUND_HOW = ("Each the mean over seeds of its runs' mean evaluation return, every evaluation on the env's own reward: "
              "trained under iid noise (std 0.5) with the noise's own control cost refunded, by charging the cost on "
              "the nominal action (refund nominal: --confounder-ctrl-cost nominal, cells iidrefund_*) or by adding "
              "its mean as a constant a step (refund mean: --confounder-ctrl-cost mean, cells iidmean_*), or its randomness "
              "alone, by charging the cost on the nominal action plus that constant (refund expected: "
              "--confounder-ctrl-cost expected, cells iidexpected_*), against the same "
              "trained on the env's own cost (iid_*); the oracle's lead is the oracle minus SAC under each. 95% Welch t "
              "interval (over the two cells, or the four for the lead); detectable: the smallest difference these "
              "seeds would detect (5% test, 80% power).")
BOOT_HOW = ("Each the mean over seeds of its runs' mean evaluation return, every evaluation on the env's own reward: the "
            "oracle (SAC with --critic-action executed) trained under the noise (std 0.5) with --bootstrap-noise, its "
            "target at clip(pi(s') + u') for u' a draw of the next step's noise given this step's (a fresh draw under "
            "iid), against the same oracle bootstrapping at pi(s'): under iid noise on the env's own control cost "
            "(cells iidboot_oracle, iid_oracle) and with the noise's mean cost refunded (--confounder-ctrl-cost mean: "
            "iidmeanboot_oracle, iidmean_oracle), under AR(1) rho 0.95 (ar1boot_oracle, ar1_oracle), also with u' "
            "drawn from the noise's marginal as if it were iid (--bootstrap-marginal: ar1margboot_oracle), and under "
            "the episodic bias, u' = u (episodicboot_oracle, episodic_oracle), also with u' from the marginal "
            "(episodicmargboot_oracle). The row 'paid less refunded' gives the noisy bootstrap's effect on each cost "
            "and their difference, 'AR(1) less iid' and 'episodic less iid' its effect under each noise and theirs, "
            "'u' given u against from the marginal' the two noisy bootstraps under each memory noise (ar1boot_oracle "
            "and ar1margboot_oracle, episodicboot_oracle and episodicmargboot_oracle). 95% Welch t interval; "
            "detectable: the smallest difference these seeds would detect (5% test, 80% power).")
BOOT_COLUMNS = ["noise, control cost", "evaluation", "seeds", "noisy bootstrap", "noise-free bootstrap",
                "difference [95% CI]", "detectable", ""]
REFUND_COLUMNS = ["refund", "method", "evaluation", "seeds (refunded/env's cost)", "refunded", "env's cost",
                  "difference [95% CI]", "detectable", ""]


SCALED_HOW = ("gap = oracle minus SAC, each the mean over seeds of its runs' mean clean evaluation return, under iid "
              "noise at the innovation's std s and at the map's std s_0; the account predicts the gap at s to be "
              "(s / s_0)^2 times the gap at s_0. 95% Welch t intervals (the gap's over its two cells, the contrast's "
              "over all four); detectable: the smallest contrast these seeds would detect (5% test, 80% power).")
SCALED_COLUMNS = ["evaluation", "std s / s_0", "seeds (SAC/oracle at s, at s_0)", "gap at s [95% CI]", "gap at s_0",
                  "(s / s_0)^2", "predicted gap at s", "gap less predicted [95% CI]", "detectable", ""]


def section(title, text, columns, rows):
    """A report section: its heading, one paragraph saying how its figures were made, and its table."""
    header = "|" + "".join(f" {c} |" if c else " |" for c in columns)
    return [f"## {title}", "", text, "", header, "|" + "---|" * len(columns), *rows, ""]


def map_markdown(table_cells, reps=REPS):
    """The mujoco-map's tables, per env and memory confounder c: each c_method against c_sac and c_oracle
    (probability of improvement, clean and confounded); where the iid cells are there as the control, the
    difference-in-differences of ``did`` for the oracle (the effect of confounding) and, for each method that has
    its own iid cell, the same contrast of its gain over SAC (what of that gain the confounding explains)."""
    lines = []
    for e in sorted({e for _, e in table_cells}):
        get = lambda m: table_cells.get((m, e))  # noqa: E731
        sac_iid, oracle_iid = get("iid_sac"), get("iid_oracle")
        rows, pairs, gains = [], [], []
        for c in ("iid", *MEMORY_CONFOUNDERS):
            sac, oracle = get(f"{c}_sac"), get(f"{c}_oracle")
            if sac is None or oracle is None:
                continue
            for (m, e2), cell in table_cells.items():
                if e2 != e or not m.startswith(f"{c}_") or m in (f"{c}_sac", f"{c}_oracle") or len(cell["seeds"]) < 2:
                    continue
                ps = [improvement(cell[n]["scores"], ref[n]["scores"], reps) for n in ("clean", "confounded")
                      for ref in (sac, oracle)]
                rows.append(f"| {m} | {len(cell['seeds'])} | {cell['clean']['mean']:.2f} ± {cell['clean']['se']:.2f} "
                            f"| {cell['confounded']['mean']:.2f} ± {cell['confounded']['se']:.2f} | "
                            + " | ".join(f"{p:.2f} [{lo:.2f}, {hi:.2f}]" for p, lo, hi in ps) + " |")
                method = split_label(m)[1]
                own_iid = get(f"iid_{method}")
                if c != "iid" and sac_iid is not None and own_iid is not None and len(own_iid["seeds"]) >= 2:
                    gains += [did_row(f"{method} | {c}", n, sac, cell, sac_iid, own_iid, method)
                              for n in ("clean", "confounded")]
            if c != "iid" and sac_iid is not None and oracle_iid is not None:
                pairs += [did_row(c, n, sac, oracle, sac_iid, oracle_iid, "oracle") for n in ("clean", "confounded")]
            boot, boot_iid = get(f"{c}boot_oracle"), get("iidboot_oracle")  # both oracles bootstrapping under the noise
            if c != "iid" and sac_iid is not None and boot and boot_iid:
                pairs += [did_row(f"{c}, noisy bootstrap", n, sac, boot, sac_iid, boot_iid, "oracle")
                          for n in ("clean", "confounded")]
        if pairs:
            lines += section(f"{e}: the effect of confounding (difference-in-differences)",
                             "gap = oracle (SAC with --critic-action executed) minus SAC, " + DID_HOW + " The gap under "
                             "iid is what learning on the executed action gives anyway.",
                             ["confounder", "evaluation", "seeds (SAC/oracle, iid)", *DID_COLUMNS], pairs)
        small, small_oracle = get("iidinnov_sac"), get("iidinnov_oracle")
        if small and small_oracle and sac_iid and oracle_iid:
            lines += section(f"{e}: the oracle's lead under iid noise at the AR(1) innovation's std, against the "
                             "residual-share account", SCALED_HOW, SCALED_COLUMNS,
                             [scaled_row(sac_iid, oracle_iid, small, small_oracle)])
        clean_sac = get("none_sac")
        costs = [cost_row(c, m, get(f"{c}_{m}"), clean_sac) for c in ("iid", *REFUNDS, *MEMORY_CONFOUNDERS)
                 for m in ("sac", "oracle") if clean_sac and get(f"{c}_{m}")]
        if costs:
            lines += section(f"{e}: what training under each noise costs, against SAC trained without it", COST_HOW,
                             COST_COLUMNS, costs)
        if refunds := refund_rows(get):
            lines += section(f"{e}: what the noise's own control cost does, against the same cells with it refunded",
                             REFUND_HOW, REFUND_COLUMNS, refunds)
        if boots := boot_rows(get):
            lines += section(f"{e}: the oracle bootstrapping at its next action under a draw of the next noise",
                             BOOT_HOW, BOOT_COLUMNS, boots)
        if rows:
            lines += section(f"{e}: each method against SAC and the oracle under the same confounder",
                             "Mean +- s.e. over seeds; P(X > Y) by rliable with a 95% bootstrap interval (0.5: no "
                             "difference).", ["method", "seeds", "clean", "confounded", "P(> SAC) clean",
                                              "P(> oracle) clean", "P(> SAC) confounded", "P(> oracle) confounded"], rows)
        if gains:
            lines += section(f"{e}: each method's gain over SAC, under memory noise against under iid",
                             "gap = the method minus SAC, " + DID_HOW + " The gap under iid is what the method gives "
                             "where nothing is confounded; a resolved effect is a gain (or loss) that the confounding "
                             "explains.", ["method", "confounder", "evaluation", "seeds (SAC/method, iid)", *DID_COLUMNS],
                             gains)
    return lines


def fmt_steps(steps):
    return "/".join(f"{s / 1e6:g}M" if s >= 1e6 else f"{s / 1e3:g}k" if s >= 1e3 else str(s) for s in steps)


def table(table_cells, methods, envs, render):
    lines = ["| method | " + " | ".join(envs) + " |", "|---|" + "---|" * len(envs)]
    for m in methods:
        row = [render(table_cells[(m, e)]) if (m, e) in table_cells else "" for e in envs]
        lines.append(f"| {m} | " + " | ".join(row) + " |")
    return lines


def markdown(table_cells, folder, commands=(), baselines=("sac",), reps=REPS):
    methods = sorted({m for m, _ in table_cells})
    envs = sorted({e for _, e in table_cells})
    star = lambda c: " *" if len(c["seeds"]) < 2 else ""  # noqa: E731
    lines = [f"# Results: {folder}", "",
             "Mean +- standard error over seeds of each run's mean evaluation return (deterministic policy, raw "
             "returns); * marks cells with fewer than 2 seeds. IQM: interquartile mean over seeds with a 95% "
             "bootstrap confidence interval.", ""]
    if commands:
        lines[1:1] = ["", "Produced by:", "", "```bash", *commands, "```"]
    for name, title in (("clean", "Evaluation without confounders"), ("confounded", "Evaluation with confounders")):
        lines += [f"## {title}", ""]
        lines += table(table_cells, methods, envs, lambda c: f"{c[name]['mean']:.1f} ± {c[name]['se']:.1f}{star(c)}")
        lines += ["", f"IQM [95% CI], {title.lower()}:", ""]
        lines += table(table_cells, methods, envs,
                       lambda c: f"{c[name]['iqm']:.1f} [{c[name]['iqm_ci'][0]:.1f}, {c[name]['iqm_ci'][1]:.1f}]")
        lines.append("")
    for baseline in baselines:
        lines += improvement_markdown(table_cells, baseline, reps)
    lines += map_markdown(table_cells, reps)
    lines += sweep_markdown(table_cells)
    lines += parity_markdown(table_cells, reps=reps)
    lines += lq_markdown(table_cells)
    lines += ["## Seeds and budget of each cell", "", "| method | env | seeds | steps | trained with |",
              "|---|---|---|---|---|"]
    for (m, e), c in table_cells.items():
        # runs from before a confounder field existed describe as its default: one entry, not two
        trained = "; ".join(dict.fromkeys(_describe(json.loads(t)) for t in c["train_confounder"]))
        seeds = " ".join(map(str, c["seeds"]))
        for path in sorted(set(c.get("scores_from", {}).values())):
            named = " ".join(k for k, v in c["scores_from"].items() if v == path)
            seeds += f" ({named}: scores from {path}, runs not kept)"
        lines.append(f"| {m} | {e} | {seeds} | {fmt_steps(c['steps'])} | {trained} |")
    return "\n".join(lines) + "\n"


def _describe(confounder):
    if not confounder or confounder.get("kind") == "none":
        return "no confounder"
    kind = confounder["kind"]
    if kind == "replace":
        return f"replace alpha={confounder['prob']}"
    extra = {"ar1": f" rho={confounder['rho']}", "ma": f" H={confounder['horizon']}"}.get(kind, "")
    if confounder.get("ctrl_cost", "executed") != "executed":  # --confounder-ctrl-cost
        extra += f" ctrl_cost={confounder['ctrl_cost']}"
    return f"{kind} mean={confounder['mean']} std={confounder['std']}{extra}"


def scalars(run_dir):
    """Every scalar tag of a run's TensorBoard events, read once: {tag: [(step, value), ...]} in the order logged."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def training_curve(run_dir, n=50):
    """charts/episodic_return from the run's TensorBoard events as (steps, returns)."""
    events = scalars(run_dir).get("charts/episodic_return")
    if events is None:
        return None
    return np.array([step for step, _ in events]), np.array([value for _, value in events])


def band(ax, curves, label, color=None):
    """Mean +- standard error of curves given as (x, y), on a common grid over the range all of them cover."""
    curves = [c for c in curves if c is not None and len(c[0]) > 0]
    if not curves:
        return
    lo, hi = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
    grid = np.linspace(lo, hi, 50) if hi > lo else np.array([lo])
    ys = np.array([np.interp(grid, x, y) for x, y in curves])
    mean = ys.mean(0)
    se = ys.std(0, ddof=1) / np.sqrt(len(ys)) if len(ys) > 1 else np.zeros_like(mean)
    ax.plot(grid, mean, label=f"{label} (n={len(ys)})", color=color)
    ax.fill_between(grid, mean - se, mean + se, alpha=0.25, color=color)


# one colour per method in every panel of every report (a cell's method is its label less its setting)
METHOD_COLORS = {"sac": "#1f77b4", "oracle": "#2ca02c", "sac_qexec": "#2ca02c", "sac_qiv": "#d62728",
                 "dosac": "#ff7f0e", "dosac_own": "#ffbb78", "dosac_shuffled": "#8c564b", "dosac_buffer": "#e377c2",
                 "dosac_buffer_k4": "#7f7f7f", "dosac_buffer_bdexec": "#bcbd22", "dosac_qexec": "#17becf",
                 "dosac_qiv": "#c49c94", "sac_h1": "#9467bd", "sac_h4": "#5b2c83", "sac_h16": "#c5b0d5",
                 "sac_h1_model": "#e7298a", "sac_h1_model_reset": "#a6761d", "sac_h16_gru": "#1b9e77",
                 "sac_h16_gru_model_reset": "#66a61e",
                 "sac_trained_clean": "#000000", "sac_paper_hp": "#aec7e8", "td3": "#98df8a", "ddpg": "#ff9896",
                 "ppo": "#dbdb8d", "rpo": "#9edae5", "ace": "#f7b6d2"}
# the methods a panel of curves shows first (at most PANEL_METHODS; the report's tables have every one)
PANEL_ORDER = ["sac", "oracle", "sac_qexec", "sac_h1", "sac_h1_model", "sac_h1_model_reset", "sac_h16_gru_model_reset",
               "sac_h16_gru", "sac_h4", "sac_qiv",
               "dosac", "sac_h16", "dosac_own", "dosac_buffer_bdexec", "dosac_qexec", "dosac_qiv", "dosac_shuffled", "dosac_buffer",
               "dosac_buffer_k4"]
PANEL_METHODS = 6
SETTING = re.compile(r"^((?:rho[\d.]+|episodic)_g[\d.]+|iidinnov|iidrefund|iidmeanboot|iidmean|iidexpected|iidboot|iid|ar1margboot|ar1boot|ar1|episodicmargboot|episodicboot|episodic|none)_(.+)$")


def split_label(label):
    """(setting, method) of a cell label: confounded-lq's 'rho0.8_g0_sac' -> ('rho0.8_g0', 'sac'), mujoco-map's
    'episodic_sac_h4' -> ('episodic', 'sac_h4'); a plain method name has no setting (None)."""
    match = SETTING.match(label)
    return (match.group(1), match.group(2)) if match else (None, label)


FALLBACK_COLORS = ["#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#31a354", "#756bb1",
                   "#636363", "#e6550d"]


DISPLAY = {"sac": "SAC", "sac_qexec": "oracle (critic on a + u)", "oracle": "oracle (critic on a + u)",
           "dosac_qexec": "DoSAC, critic on a + u", "sac_qiv": "SAC, iv critic (u hidden)", "sac_h1": "SAC, history 1",
           "sac_h4": "SAC, history 4", "sac_h16": "SAC, history 16", "dosac": "DoSAC (paper mode)",
           "dosac_own": "DoSAC (its own width 512, lr 1e-3)",
           "sac_h1_model": "SAC, history 1, next-state loss",
           "sac_h1_model_reset": "SAC, history 1, next-state loss, still past",
           "sac_h16_gru": "SAC, history 16 through a GRU",
           "sac_h16_gru_model_reset": "SAC, history 16 through a GRU, next-state loss, still past"}


def display(label):
    """A method's name on a figure: DISPLAY's words where it has them, else the cell's method."""
    method = split_label(label)[1]
    return DISPLAY.get(method, method)


def palette(labels):
    """{label: colour}: each method's fixed colour (METHOD_COLORS), the same in every panel and report; methods
    outside it take FALLBACK_COLORS in the order of their names, distinct within the report."""
    unknown = sorted({split_label(m)[1] for m in labels} - set(METHOD_COLORS))
    extra = {m: FALLBACK_COLORS[i % len(FALLBACK_COLORS)] for i, m in enumerate(unknown)}
    return {m: METHOD_COLORS.get(split_label(m)[1]) or extra[split_label(m)[1]] for m in labels}


def method_color(label):
    return palette([label])[label]


def in_panel_order(labels):
    """The labels in PANEL_ORDER of their methods (the others after, alphabetically)."""
    rank = {m: i for i, m in enumerate(PANEL_ORDER)}
    return sorted(labels, key=lambda m: (rank.get(split_label(m)[1], len(rank)), m))


def panel_methods(methods):
    """At most PANEL_METHODS of a panel's methods, in PANEL_ORDER."""
    return in_panel_order(methods)[:PANEL_METHODS]


def cell_plots(table_cells, out):
    """The ConfoundedLQ-v0 figures, drawn from the report's cells (so also from a committed report.json):
    lq_lambda.png, lambda's IQM and 95% interval per method, one panel per setting (the headline figure), and
    lq_gains.png, the actor's gain k_hat over training (median over seeds), one panel per setting."""
    lq = {m: c for (m, e), c in table_cells.items() if "lq" in c}
    if not lq:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = sorted({split_label(m)[0] for m in lq}, key=lambda x: (x is None, str(x)))
    colors = palette(list(lq))
    by_setting = {st: [m for m in lq if split_label(m)[0] == st] for st in settings}
    defined = [st for st in settings if any(abs(lq[m]["lq"]["k_obs"].get("mean", 1.0) - 1.0) >= 0.1 for m in by_setting[st])]
    longest = max((len(display(m)) for st in defined for m in by_setting[st]), default=0)
    width = max(max(3.2, 1.6 + 0.07 * longest) * len(defined), 5.5)  # room for the labels; one panel, the title
    fig, axes = plt.subplots(1, len(defined), figsize=(width, 4.2), squeeze=False, sharex=True)
    for ax, st in zip(axes[0], defined):  # lambda is undefined where nothing is confounded (k_obs = k_do)
        names = in_panel_order(by_setting[st])
        for y, m in enumerate(names):
            q = lq[m]["lq"]["lambda"]
            if "iqm" not in q or abs(lq[m]["lq"]["k_obs"].get("mean", 1.0) - 1.0) < 0.1:
                continue  # lambda undefined where nothing is confounded
            point, lo, hi = q["iqm"]
            ax.errorbar([point], [y], xerr=[[point - lo], [hi - point]], fmt="o", color=colors[m], capsize=3)
        ax.set_yticks(range(len(names)), [display(m) for m in names], fontsize=8)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.axvline(1.0, color="k", lw=0.8, ls="--")
        ax.set_xlim(-1.0, 2.0)
        ax.set_title(st, fontsize=9)
        ax.set_xlabel("lambda, IQM [95% CI]")
        ax.invert_yaxis()
    fig.suptitle("ConfoundedLQ-v0: 0 deconfounded (solid), 1 confounded (dashed)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "lq_lambda.png", dpi=110)
    plt.close(fig)
    fig, axes = plt.subplots(1, len(settings), figsize=(3.6 * len(settings), 3.4), squeeze=False, sharey=True)
    for ax, st in zip(axes[0], settings):
        for m in panel_methods(by_setting[st]):
            points = [p for p in lq[m]["lq"]["periodic"] if "k_hat" in p]
            ax.plot([p["step"] for p in points], [p["k_hat"] for p in points], marker=".", color=colors[m],
                    label=f"{display(m)} (n={len(lq[m]['seeds'])})")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_ylim(0.0, 2.5)
        ax.set_title(st, fontsize=9)
        ax.set_xlabel("environment steps")
        ax.legend(fontsize=7, loc="upper right")
    axes[0][0].set_ylabel("k_hat, median over seeds (k_do = 1)")
    fig.tight_layout()
    fig.savefig(out / "lq_gains.png", dpi=110)
    plt.close(fig)
    return ["lq_lambda.png", "lq_gains.png"]


def map_plot(table_cells, out):
    """map_returns.png for the mujoco-map cells: a row of panels per env, a column per confounder (iid first, the
    control), each method's final return, clean (filled) and under the noise (open), mean +- standard error over
    seeds."""
    kinds = ("iid", *MEMORY_CONFOUNDERS)  # the control first
    panels = {(e, split_label(m)[0]) for m, e in table_cells if split_label(m)[0] in kinds}
    if not panels:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({e for e, _ in panels})
    columns = [k for k in kinds if any(st == k for _, st in panels)]
    # one row per method in every panel (a shared axis, its names once per row of panels, on the left)
    names = in_panel_order({m for m, e in table_cells if (e, split_label(m)[0]) in panels})
    rows = list(dict.fromkeys(display(m) for m in names))
    fig, axes = plt.subplots(len(envs), len(columns), figsize=(1.6 + 3.4 * len(columns),
                                                               (1.0 + 0.38 * len(rows)) * len(envs)),
                             sharey=True, squeeze=False)
    colors = palette([m for m, _ in table_cells])
    for i, e in enumerate(envs):
        for ax, st in zip(axes[i], columns):
            if (e, st) not in panels:
                ax.set_axis_off()
                continue
            for m in [m for m in names if (m, e) in table_cells and split_label(m)[0] == st]:
                c, y = table_cells[(m, e)], rows.index(display(m))
                for name, face in (("clean", colors[m]), ("confounded", "white")):
                    se = c[name]["se"] if np.isfinite(c[name]["se"]) else 0.0
                    ax.errorbar([c[name]["mean"]], [y], xerr=[se], fmt="o", color=colors[m], mfc=face, capsize=3)
                ax.annotate(f"n={len(c['seeds'])}", (c["clean"]["mean"], y), textcoords="offset points",
                            xytext=(0, 5), ha="center", fontsize=7, color="0.35")
            ax.set_title(f"{e}, trained under {st}", fontsize=9)
            ax.set_xlabel("return: filled clean, open noisy", fontsize=8)
            ax.grid(axis="x", alpha=0.3)
        first = next(ax for ax, st in zip(axes[i], columns) if (e, st) in panels)  # the row's names on its first panel
        first.set_yticks(range(len(rows)), rows, fontsize=8)
        first.tick_params(labelleft=True)
    axes[0][0].set_ylim(len(rows) - 0.5, -0.5)
    fig.tight_layout()
    fig.savefig(out / "map_returns.png", dpi=110)
    plt.close(fig)
    return ["map_returns.png"]


def plots(runs, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({r["env"] for r in runs})
    methods = sorted({r["method"] for r in runs})
    colors = palette(methods)
    written = []
    rows = [("training return", None), ("evaluation, clean", "clean"), ("evaluation, confounded", "confounded")]
    # a column per env and setting (confounded-lq's rho / gamma, mujoco-map's confounder), at most PANEL_METHODS each
    columns = [(env, st, panel_methods([m for m in methods if split_label(m)[0] == st and
                                        any(r["env"] == env and r["method"] == m for r in runs)]))
               for env in envs for st in sorted({split_label(r["method"])[0] for r in runs if r["env"] == env},
                                                key=str)]
    fig, axes = plt.subplots(3, len(columns), figsize=(4.5 * len(columns), 9), squeeze=False)
    for j, (env, st, names) in enumerate(columns):
        for m in names:
            group = [r for r in runs if r["env"] == env and r["method"] == m]
            for i, (_, key) in enumerate(rows):
                if key is None:
                    curves = [training_curve(r["dir"]) for r in group]
                else:
                    curves = [(np.array([p["step"] for p in r["summary"]["eval"].get("periodic", [])]),
                               np.array([p[key] for p in r["summary"]["eval"].get("periodic", [])])) for r in group]
                band(axes[i][j], curves, display(m), colors[m])
        axes[0][j].set_title(env if st is None else f"{env}, {st}")
        for i, (title, _) in enumerate(rows):
            axes[i][j].set_ylabel(title)
            axes[i][j].set_xlabel("environment steps")
    for j in range(len(columns)):  # each column's methods named above it
        axes[0][j].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "learning_curves.png", dpi=100)
    plt.close(fig)
    written.append("learning_curves.png")
    for key, (field, label) in SWEEPS.items():
        if not any(r["summary"]["eval"].get(key) for r in runs):
            continue
        fig, axes = plt.subplots(1, len(envs), figsize=(4.5 * len(envs), 3.5), squeeze=False)
        for j, env in enumerate(envs):
            for m in methods:
                group = [r["summary"]["eval"].get(key, []) for r in runs if r["env"] == env and r["method"] == m]
                band(axes[0][j], [(np.array([p[field] for p in g]), np.array([p["mean"] for p in g]))
                                  for g in group if g], m, colors[m])
            axes[0][j].set_title(env)
            axes[0][j].set_xlabel(label)
            axes[0][j].set_ylabel("evaluation return")
        axes[0][0].legend(fontsize=8)
        fig.tight_layout()
        name = sweep_png(field)
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        written.append(name)
    return written


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="*", help="folders holding run folders with summary.json (searched recursively); "
                   "a run in several is taken from the first")
    p.add_argument("--replot", nargs="+", default=None, metavar="OUT", help="redraw the figures that need only the "
                   "cells (lq_lambda.png, lq_gains.png, map_returns.png) into OUT from OUT/report.json, a committed report whose runs are "
                   "gone, and the report.json of each further folder named (their cells beside OUT's)")
    p.add_argument("--out", default=None, help="where to write (default RUNS/report, of the first folder)")
    p.add_argument("--keep-runs", action="store_true", help="also copy what the report read of each run (summary.json "
                   "and events) to OUT/runs/RUN_NAME; pass OUT/runs again to a later report to include them")
    p.add_argument("--no-plots", action="store_true", help="tables only (no matplotlib needed)")
    p.add_argument("--command", action="append", default=[], help="a command that produced the runs, printed at the "
                   "top of the report (repeatable)")
    p.add_argument("--baseline", action="append", default=[], help="a method that the others' probability of "
                   "improvement is computed against (repeatable; default sac)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="report only the runs of these seeds (a "
                   "replication's fresh seeds apart from the ones whose result prompted it)")
    p.add_argument("--scores-from", nargs="+", default=[], metavar="REPORT_JSON", help="pool the per-seed scores "
                   "of these earlier report.json files for the seeds no run has (their runs were not kept); the "
                   "figures draw the runs only")
    p.add_argument("--reps", type=int, default=REPS, help=f"bootstrap resamples of every interval (default {REPS})")
    args = p.parse_args(argv)
    if args.reps < 1:
        print(f"error: --reps must be a positive number of bootstrap resamples, got {args.reps}", file=sys.stderr)
        return 2
    if args.replot:
        saved = {}
        for folder in reversed(args.replot):  # a cell in several reports is taken from the first named
            saved |= json.loads((Path(folder) / "report.json").read_text())
        saved_cells = {tuple(k.split("|")): c for k, c in saved.items()}
        written = cell_plots(saved_cells, Path(args.replot[0])) + map_plot(saved_cells, Path(args.replot[0]))
        print(f"{len(saved)} cells -> {args.replot[0]}: {' '.join(written) or 'no figure drawn from cells'}")
        return 0
    if not args.runs:
        p.error("give the run folders, or --replot OUT")
    runs = load_runs(*args.runs, seeds=args.seeds)
    if not runs:
        of_seeds = f" of seeds {' '.join(map(str, args.seeds))}" if args.seeds else ""
        print(f"error: no finished run (summary.json with eval){of_seeds} under {' '.join(args.runs)}", file=sys.stderr)
        return 2
    try:
        prior = scores_from(args.scores_from, {(r["method"], r["env"], r["seed"]) for r in runs}, args.seeds)
    except (OSError, ValueError, KeyError, AttributeError) as e:  # missing, unreadable, not a report, a mixed cell
        print(f"error: --scores-from: {e}", file=sys.stderr)
        return 2
    out = Path(args.out or Path(args.runs[0]) / "report")
    out.mkdir(parents=True, exist_ok=True)
    table_cells = cells(runs + prior, args.reps)
    (out / "report.md").write_text(markdown(table_cells, " ".join(args.runs), args.command, args.baseline or ["sac"],
                                            args.reps))
    (out / "report.json").write_text(json.dumps({f"{m}|{e}": c for (m, e), c in table_cells.items()}, indent=2))
    written = [] if args.no_plots else plots(runs, out) + cell_plots(table_cells, out) + map_plot(table_cells, out)
    if args.keep_runs:
        keep_runs(runs, out / "runs")
    pooled = f" and {len(prior)} earlier seeds' scores" if prior else ""
    print(f"{len(runs)} runs{pooled}, {len(table_cells)} cells -> {out}/report.md {' '.join(written)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
