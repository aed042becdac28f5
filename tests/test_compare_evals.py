"""experiments/compare_evals.py: the paired comparison of two eval reports, against hand
counts and the binomial distribution's definition."""

import json
import math

import numpy as np
import pytest

from experiments import compare_evals as ce
from oat_jax import evaluate as ev
from oat_jax.cli import OatError


def _report(success: dict[str, list[int]], **settings) -> dict:
    names = list(success)
    ok = np.array([success[n] for n in names], bool)
    r = ev.summarize(names, ok, np.full(ok.shape, 50))
    r["settings"] = {
        "episodes_per_task": ok.shape[1],
        "first_episode": 0,
        "init_seed": 0,
        "seed": 0,
        "control_hz": 10.0,
        **settings,
    }
    return r


def test_mcnemar_exact_p_against_the_binomial_definition():
    # 8 vs 1 discordant: 2 * (C(9,0) + C(9,1)) / 2^9
    assert ce.mcnemar_exact_p(8, 1) == pytest.approx(2 * (1 + 9) / 512)
    assert ce.mcnemar_exact_p(1, 8) == ce.mcnemar_exact_p(8, 1)
    assert ce.mcnemar_exact_p(3, 3) == 1.0 and ce.mcnemar_exact_p(0, 0) == 1.0
    # 10 vs 0: 2 / 2^10
    assert ce.mcnemar_exact_p(10, 0) == pytest.approx(2 / 1024)
    # against a direct sum of the pmf
    n, k = 30, 9
    pmf = [math.comb(n, i) * 0.5**n for i in range(n + 1)]
    assert ce.mcnemar_exact_p(n - k, k) == pytest.approx(2 * sum(pmf[: k + 1]))


def test_compare_counts_discordant_episodes_per_suite_and_overall(tmp_path):
    a = _report({"spatial/0": [1, 0, 0, 1], "spatial/1": [0, 0, 1, 1], "long/0": [0, 0, 0, 0]})
    b = _report({"spatial/0": [1, 1, 1, 0], "spatial/1": [0, 0, 1, 1], "long/0": [1, 0, 0, 0]})
    c = ce.compare(a, b)
    sp, ov = c["suites"]["spatial"], c["overall"]
    assert (sp["b_only"], sp["a_only"], sp["episodes"]) == (2, 1, 8)
    assert sp["rate_a"] == 0.5 and sp["rate_b"] == 0.625 and sp["diff"] == 0.125
    assert (ov["b_only"], ov["a_only"], ov["tasks"]) == (3, 1, 3)
    assert ov["rate_a"] == pytest.approx((0.5 + 0.5 + 0) / 3)
    assert ov["rate_b"] == pytest.approx(b["overall"]["success_rate"])
    assert ov["p"] == pytest.approx(2 * (1 + 4) / 16)
    assert c["suites"]["long"]["p"] == 1.0  # 1 vs 0: 2 * 1/2
    table = ce.format_table(c)
    assert "spatial" in table and "+0.125" in table
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    out = tmp_path / "cmp.json"
    got = ce.main([str(pa), str(pb), f"--out={out}"])
    assert json.loads(out.read_text())["overall"] == got["overall"] == ov


def test_unpaired_or_bad_reports_are_named(tmp_path):
    a = _report({"spatial/0": [1, 0]})
    with pytest.raises(ValueError, match=r"settings.init_seed: 0 vs 1"):
        ce.compare(a, _report({"spatial/0": [1, 0]}, init_seed=1))
    with pytest.raises(
        ValueError, match=r"other tasks: \['spatial/0'\] in A only, \['spatial/1'\] in B only"
    ):
        ce.compare(a, _report({"spatial/1": [1, 0]}))
    with pytest.raises(ValueError, match="settings.episodes_per_task: 2 vs 3"):
        ce.compare(a, _report({"spatial/0": [1, 0, 1]}))
    pa = tmp_path / "a.json"
    pa.write_text(json.dumps(a))
    with pytest.raises(OatError, match="no report at"):
        ce.main([str(pa), str(tmp_path / "none.json")])
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(OatError, match="is not JSON"):
        ce.main([str(pa), str(bad)])
    other = tmp_path / "other.json"
    other.write_text(json.dumps(_report({"spatial/0": [1, 0]}, seed=3)))
    with pytest.raises(OatError, match="do not pair up: the runs differ in settings.seed"):
        ce.main([str(pa), str(other)])
