"""`slmpc bench` smoke test on tiny sizes (no timing asserts: benchmarks measure, tests check)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slmpc.bench import ga, peer, qp, steps, suite


@pytest.fixture
def tiny(monkeypatch):
    monkeypatch.setattr(steps, "GA_OPTIONS", {"population": 8, "generations": 1, "seed": 0})
    monkeypatch.setattr(steps, "HORIZON", 6)
    monkeypatch.setattr(steps, "SEGMENTS", 2)
    monkeypatch.setattr(suite, "QUICK_SIZES", (2, 4))
    for module in (ga, peer):
        for name, value in {"HORIZON": 6, "SEGMENTS": 3, "POPULATION": 8, "GENERATIONS": 2}.items():
            if hasattr(module, name):
                monkeypatch.setattr(module, name, value)
    monkeypatch.setattr(peer, "WARMUP_STEPS", 1)
    real_ga, real_qp, real_peer = ga.main, qp.main, peer.run
    monkeypatch.setattr(ga, "main", lambda argv: real_ga(
        ["--steps", "1", "--warmup", "1", "--repeats", "1", "--sizes", "2", "4", *argv[:2]]))
    monkeypatch.setattr(qp, "main", lambda argv: real_qp(
        [*argv[:2], "--steps", "2", "--numpy-steps", "1", "--gap-samples", "1", "--configs", "CT-QP batched"]))
    monkeypatch.setattr(peer, "run", lambda **kw: real_peer(**{**kw, "duration": 2 * peer.DT, "jit": False}))


def test_bench_quick_runs_every_section_and_writes_json(tmp_path, tiny):
    from io import StringIO

    from rich.console import Console

    summary = suite.run_bench(quick=True, out=tmp_path, progress=False, console=Console(file=StringIO(), width=200))
    assert set(summary["sections"]) == {"steps", "ga", "qp", "peer"}
    data = json.loads((tmp_path / "steps_quick.json").read_text())
    names = {(r["robot"], r["controller"]) for r in data["rows"]}
    for controller in steps.CONTROLLERS:
        assert ("two_link", controller) in names and ("7-joint", controller) in names
    for r in data["rows"]:
        assert r["solve_ms"]["median"] >= 0 and np.isfinite(r["cost"])
        assert r["steps"] >= 1
    assert set(data["exponents"]) == {"FS-GA", "CT-GA"}
    assert (tmp_path / "scaling_quick.png").stat().st_size > 0
    for name in ("ga_quick.json", "qp_quick.json", "peer_quick.json", "bench_quick.json"):
        assert json.loads((tmp_path / name).read_text())


def test_fit_exponent_recovers_a_power_law():
    ns = np.array([4, 8, 16, 32])
    assert steps.fit_exponent(ns, 3.0 * ns**2.0) == pytest.approx(2.0)
    assert steps.fit_exponent(ns, 0.5 * ns) == pytest.approx(1.0)


def test_offset_free_paired_overhead_times_both_controllers_on_one_trajectory():
    """The paired overhead section on a short run: each filter's controller and the plain
    one timed step by step, their difference and both solvers' iterations recorded."""
    from slmpc.bench import offset_free
    from slmpc.bench.step_breakdown import WARMUP

    out = offset_free.measure_overhead_paired(steps=WARMUP + 12, rounds=1)
    for name in offset_free.PAIRED:
        v = out[name]
        assert v["median"] > 0 and v["plain_median"] > 0 and np.isfinite(v["paired_added_ms"])
        assert v["iterations_mean"] >= 1 and v["plain_iterations_mean"] >= 1 and np.isfinite(v["final_error"])
        # the steps with the same solver work: a subset, counted (the first steps' plans agree)
        assert v["steps"] == 12 and 1 <= v["same_iterations_steps"] <= 12
        assert np.isfinite(v["same_iterations_added_ms"]) and v["same_iterations_plain_median"] > 0
    assert sum(row[1].endswith("on the same states") for row in offset_free.rows({"overhead_paired": out})) == 2


def test_offset_free_overhead_section_times_every_filter():
    """The overhead section on a short run: every variant timed, each filter's own update
    timed and split from the controller's share, and the filters' jumps recorded."""
    from slmpc.bench import offset_free

    out = offset_free.measure_overhead(steps=offset_free.OVERHEAD_BLOCK * 3 + 20, rounds=1)
    for name in offset_free.OVERHEAD_VARIANTS:
        assert out[name]["median"] > 0 and np.isfinite(out[name]["final_error"])
    for name in ("offset-free", offset_free.PER_JOINT, offset_free.STEADY):
        v = out[name]
        assert v["filter_in_step_ms"] > 0
        assert v["estimator_percent"] == pytest.approx(v["filter_share_percent"] + out["controller_share_percent"])
        assert "jumps" in v
    assert any(row[1].endswith(offset_free.PER_JOINT) for row in offset_free.rows({"overhead": out}))


def test_coupled_conditioning_explains_where_the_iterations_hold(tmp_path):
    """The conditioning section on the two chain tasks: the coupled Hessian in the metric
    of the joints' blocks, and the cost gap the cooperative iterations leave, which never
    grows (the scheme's promise) and stays inside [0, 1] of the frozen plan's gap. The
    torque-driven chain is the badly conditioned one: that is why iterated Coupled Torque
    does not reach there (the coupled-torque guide)."""
    from slmpc.bench import coupled

    out = coupled.measure_conditioning(quick=True)
    assert set(out) == {"7-joint chain, inner PD", "7-joint chain, torque"}
    for r in out.values():
        assert r["kappa_P"] >= 1 and r["kappa_frozen_blocks"] >= 1 and r["kappa_exact_blocks"] >= 1
        gaps = [r["gap_after"][k] for k in (1, 2, 3, 30)]
        assert all(-1e-9 <= g <= 1 + 1e-12 for g in gaps) and all(b <= a + 1e-12 for a, b in zip(gaps, gaps[1:]))
        assert r["iterations_per_decade"] > 0 and r["frozen_gap"] > 0
    pd, torque = out["7-joint chain, inner PD"], out["7-joint chain, torque"]
    assert torque["kappa_frozen_blocks"] > 100 * pd["kappa_frozen_blocks"]
    assert torque["gap_after"][30] > 0.5 > pd["gap_after"][30]
    # in the mass coordinates the torque-driven chain's joints are nearly apart
    for r in (pd, torque):
        assert r["kappa_mass_blocks"] < 0.1 * r["kappa_exact_blocks"]
        gaps = [r["mass_gap_after"][k] for k in (1, 2, 3, 30)]
        assert all(b <= a + 1e-12 for a, b in zip(gaps, gaps[1:])) and gaps[2] < r["gap_after"][3]
    assert torque["mass_gap_after"][3] < 0.1
    # the plain Jacobi iteration (each joint its own cost) diverges on the torque-driven
    # chain and raises the coupled cost there, where the cooperative one never does
    assert torque["jacobi"]["spectral_radius"] > 1.0 and torque["jacobi_gap_after"][30] > 1.0
    assert pd["jacobi"]["spectral_radius"] < 1.0 <= torque["jacobi"]["spectral_radius"]
    # the inner PD's stiff joints: explicit Euler over one step would blow them up
    assert pd["euler_growth_per_step"] > 2.0 and pd["fastest_mode_per_step"] > torque["fastest_mode_per_step"]
    assert pd["matrix_free_products_per_step"] > torque["matrix_free_products_per_step"] >= 1
    for r in (pd, torque):  # the curves start at the frozen plan and carry the tables' counts
        for name, key in (("cooperative", "gap_after"), ("mass", "mass_gap_after"), ("jacobi", "jacobi_gap_after")):
            assert r["gap_curves"][name][0] == pytest.approx(1.0)
            assert [r["gap_curves"][name][k] for k in (1, 2, 3, 30)] == [r[key][k] for k in (1, 2, 3, 30)]
    figure = coupled.plot_conditioning(out, tmp_path)
    assert figure.name == "iterations.png" and figure.stat().st_size > 10_000


def test_write_results_replaces_only_the_sections_run(tmp_path):
    from slmpc.reporting import write_results

    path = tmp_path / "r.json"
    write_results(path, {"machine": {"cpu": "a"}, "one": {"x": 1}, "two": {"y": 2}})
    write_results(path, {"machine": {"cpu": "b"}, "two": {"y": 3}}, sections=("two",))
    data = json.loads(path.read_text())
    assert data["one"] == {"x": 1} and data["two"] == {"y": 3}
    assert data["machine"] == {"cpu": "a"} and data["section_machines"] == {"two": {"cpu": "b"}}
    write_results(path, {"machine": {"cpu": "c"}, "two": {"y": 4}})  # no sections: the whole file
    assert json.loads(path.read_text()) == {"machine": {"cpu": "c"}, "two": {"y": 4}}


def test_coupled_matrix_free_section_counts_and_extrapolates():
    """The matrix-free product section on two sizes: its ratios are the counts times the
    measured products' quotient, and the break-even sizes solve their fitted equation."""
    from slmpc.bench import coupled

    out = coupled.measure_matrix_free(sizes=(4, 8), repeats=1)
    for r in out["sizes"].values():
        for model, count in r["products_per_step"].items():
            assert isinstance(count, int) and count >= 1
            assert r["ratio"][model] == pytest.approx(count * r["matrix_free_product_us"] / r["dense_product_us"])
    (a, b), c = out["break_even"]["free_us"], out["break_even"]["dense_us_per_N2"]
    for model in ("torque", "inner PD"):
        N, count = out["break_even"][model], out["sizes"][8]["products_per_step"][model]
        assert N > 0 and count * (a + b * N) == pytest.approx(c * N * N)


def test_coupled_semi_implicit_section_runs_both_models_and_plots(tmp_path):
    """The semi_implicit section on two small chains: every configuration has both
    coupled models' iteration, set-up and whole-step figures, the fits, and the figure."""
    from slmpc.bench import coupled

    out = coupled.measure_semi_implicit(sizes=(4, 8), repeats=1, steps=4)
    assert set(out["sizes"]) == {"inner PD, input coordinates", "torque, mass coordinates",
                                 "torque, mass coordinates, unbounded"}
    for per in out["sizes"].values():
        assert set(per) == {4, 8}
        for row in per.values():
            for model in ("fixed_state", "semi_implicit"):
                r = row[model]
                assert r["iterations_timed"] >= 1
                assert all(r[k] > 0 for k in ("per_iteration_ms", "setup_ms", "step_ms", "step_p99_ms"))
                assert r["step_p99_ms"] >= r["step_ms"]
    fit = out["fits"]["inner PD, input coordinates"]
    assert set(fit["semi_implicit_per_iteration_fit"]["quadratic_share"]) == {4, 8}
    assert coupled.plot_semi_implicit(out, tmp_path).exists()
