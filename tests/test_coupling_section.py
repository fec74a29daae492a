"""The reproduction report's Coupled-Torque section: its verdict follows its numbers."""

from slmpc.analysis.coupling import prose_coupling


def _runs(frozen, iterated):
    runs = {f"CT k={k}": {"final_error": frozen if k == 0 else iterated, "cost_vs_taylor": 1.0} for k in range(4)}
    runs["Taylor-QP"] = {"final_error": 1e-6, "cost_vs_taylor": 1.0}
    return runs


def test_verdicts(tmp_path):
    body, verdict, reason = prose_coupling({"arm": _runs(0.5, 0.01)}, tmp_path / "f.png")
    assert verdict == "partly" and 'loses the goal on "arm"' in reason and "| arm | CT k=0 |" in body
    assert prose_coupling({"arm": _runs(0.01, 0.01)}, tmp_path / "f.png")[1] == "reproduced"
    assert prose_coupling({"arm": _runs(0.5, 0.4)}, tmp_path / "f.png")[1] == "not"
    # an arm reached only in mass coordinates is named as such; without them, it is not reached
    torque = {**_runs(0.5, 0.4), "CT mass k=1": {"final_error": 0.006, "cost_vs_taylor": 1.01}}
    body, verdict, reason = prose_coupling({"arm": _runs(0.5, 0.01), "torque": torque}, tmp_path / "f.png")
    assert verdict == "partly" and 'only in mass coordinates (k = 1) on "torque"' in reason
    assert 'in the model\'s inputs (k <= 3) on "arm"' in reason and 'loses the goal on "arm" and "torque"' in reason and "| torque | CT mass k=1 |" in body


def test_the_plain_jacobi_rates_join_the_section(tmp_path):
    from slmpc.analysis.coupling import measure_jacobi

    jacobi = measure_jacobi(quick=True)
    assert set(jacobi) == {"7-joint chain, inner PD", "7-joint chain, torque", "soft arm"}
    assert jacobi["7-joint chain, torque"]["spectral_radius"] > 1.0 > jacobi["7-joint chain, inner PD"]["spectral_radius"]
    body = prose_coupling({"arm": _runs(0.5, 0.01)}, tmp_path / "f.png", jacobi)[0]
    assert "Why the iterations are cooperative" in body and "| 7-joint chain, torque | 1.32" in body
    assert "Why the iterations are cooperative" not in prose_coupling({"arm": _runs(0.5, 0.01)}, tmp_path / "f.png")[0]


def test_the_reason_names_where_the_iterations_are_linear_in_n(tmp_path):
    """Arms reached by the iterations on the coupled model applied in O(N) are named as
    such; the others, reached only on the formed model, as growing faster than N."""
    chain = {**_runs(0.5, 0.01), "CT semi-implicit k=3": {"final_error": 0.008, "cost_vs_taylor": 1.03}}
    soft = _runs(0.5, 0.01)
    body, verdict, reason = prose_coupling({"chain": chain, "soft": soft}, tmp_path / "f.png")
    assert verdict == "partly"
    assert 'on "chain" also with iterations linear in N' in reason
    assert 'on "soft" only with iterations on the formed model' in reason
    assert "| chain | CT semi-implicit k=3 |" in body
    failed = {**_runs(0.5, 0.01), "CT semi-implicit k=3": {"final_error": 0.5, "cost_vs_taylor": 3.0}}
    assert "linear in N (" not in prose_coupling({"chain": failed}, tmp_path / "f.png")[2]
