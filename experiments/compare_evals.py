"""Two `eval.py` runs on the same episodes, compared episode by episode.

    python -m experiments.compare_evals RUN_A/report.json RUN_B/report.json [--out=cmp.json]

Each episode of a task starts from the same fixed init state, so two evals of the same
tasks, episodes, init states and seed pair up. Independent binomial SEs ignore that
pairing and overstate the noise of a difference; the exact McNemar test uses only the
discordant episodes (those one run solves and the other does not). Prints, per suite and
overall: both success rates, B - A, the episodes only B solved, only A solved, and the
two-sided exact McNemar p (a binomial test of the discordant pairs at 1/2).
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

# Settings that decide which episode is which; two reports must agree on them.
PAIRING_KEYS = ("episodes_per_task", "first_episode", "init_seed", "seed", "control_hz")


def mcnemar_exact_p(b_only: int, a_only: int) -> float:
    """Two-sided exact McNemar p: 2 P(X <= min) for X ~ Binomial(b_only + a_only, 1/2),
    capped at 1 (1 with no discordant pairs)."""
    n = b_only + a_only
    if n == 0:
        return 1.0
    k = min(b_only, a_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def check_paired(a: dict, b: dict) -> None:
    """Raises ValueError naming the first setting or task the two reports differ on."""
    sa, sb = a.get("settings", {}), b.get("settings", {})
    for k in PAIRING_KEYS:
        if sa.get(k) != sb.get(k):
            raise ValueError(f"the runs differ in settings.{k}: {sa.get(k)!r} vs {sb.get(k)!r}")
    ta, tb = list(a["tasks"]), list(b["tasks"])
    if sorted(ta) != sorted(tb):
        only_a, only_b = sorted(set(ta) - set(tb)), sorted(set(tb) - set(ta))
        raise ValueError(
            f"the runs cover other tasks: {only_a[:5]} in A only, {only_b[:5]} in B only"
        )


def compare(a: dict, b: dict) -> dict:
    """{'suites': {suite: row}, 'overall': row}; a row: tasks, episodes, rate_a, rate_b
    (means of task rates, as `evaluate.summarize`), diff (rate_b - rate_a), b_only, a_only
    (discordant episodes), p (`mcnemar_exact_p`)."""
    check_paired(a, b)

    def row(names: list[str]) -> dict:
        xa = [np.asarray(a["tasks"][n]["success_by_episode"], bool) for n in names]
        xb = [np.asarray(b["tasks"][n]["success_by_episode"], bool) for n in names]
        b_only = int(sum((y & ~x).sum() for x, y in zip(xa, xb)))
        a_only = int(sum((x & ~y).sum() for x, y in zip(xa, xb)))
        rate_a = float(np.mean([x.mean() for x in xa]))
        rate_b = float(np.mean([y.mean() for y in xb]))
        return {
            "tasks": len(names),
            "episodes": int(sum(len(x) for x in xa)),
            "rate_a": rate_a,
            "rate_b": rate_b,
            "diff": rate_b - rate_a,
            "b_only": b_only,
            "a_only": a_only,
            "p": mcnemar_exact_p(b_only, a_only),
        }

    suites: dict[str, list[str]] = {}
    for name, r in a["tasks"].items():
        suites.setdefault(r["suite"], []).append(name)
    return {
        "suites": {s: row(names) for s, names in suites.items()},
        "overall": row(list(a["tasks"])),
    }


def format_table(cmp: dict) -> str:
    lines = [
        f"{'':<10} {'episodes':>8} {'A':>7} {'B':>7} {'B - A':>7} {'B only':>7} "
        f"{'A only':>7} {'p':>7}"
    ]
    for g, r in list(cmp["suites"].items()) + [("overall", cmp["overall"])]:
        lines.append(
            f"{g:<10} {r['episodes']:>8} {r['rate_a']:>7.3f} {r['rate_b']:>7.3f} "
            f"{r['diff']:>+7.3f} {r['b_only']:>7} {r['a_only']:>7} {r['p']:>7.3g}"
        )
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("report_a", help="the reference run's report.json")
    p.add_argument("report_b", help="the other run's report.json")
    p.add_argument("--out", default="", help="also write the comparison as JSON here")
    args = p.parse_args(argv)
    from oat_jax import fileio
    from oat_jax.cli import OatError

    reports = []
    for path in (args.report_a, args.report_b):
        try:
            with open(path) as f:
                reports.append(json.load(f))
        except FileNotFoundError:
            raise OatError(f"no report at {path}: pass an eval run's report.json") from None
        except json.JSONDecodeError as e:
            raise OatError(f"{path} is not JSON ({e})") from None
        if "tasks" not in reports[-1]:
            raise OatError(f"{path} holds no 'tasks': not an eval.py report")
    try:
        cmp = compare(*reports)
    except ValueError as e:
        raise OatError(f"{args.report_a} and {args.report_b} do not pair up: {e}") from None
    cmp["a"], cmp["b"] = args.report_a, args.report_b
    print(f"A: {args.report_a}\nB: {args.report_b}")
    print(format_table(cmp))
    if args.out:
        fileio.write_json(args.out, cmp)
    return cmp


if __name__ == "__main__":
    from oat_jax import cli

    cli.run_main(main)
