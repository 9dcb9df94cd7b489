"""The compile-once cache for CasADi functions: correct values, cache hits skip building."""

import casadi as ca
import numpy as np
import pytest

from solvers.trajectory.compiled import compile_functions


def _functions():
    x = ca.SX.sym("x", 3)
    f = ca.Function("cache_test_f", [x], [ca.sin(x) * ca.sumsqr(x)])
    return [f, ca.Function("cache_test_jac", [x], [ca.jacobian(f(x), x)])]


def test_compiled_values_equal_the_vm_and_a_second_call_hits_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("REDUNDANCY_BENCH_CACHE", str(tmp_path))
    names = ["cache_test_f", "cache_test_jac"]
    first, reason = compile_functions(_functions, names, b"key-1", "unit")
    if first is None and "no C compiler" in reason:
        pytest.skip(reason)
    assert first is not None, reason
    assert not first.from_cache and first.library.exists()
    x0 = np.array([0.3, -1.2, 2.0])
    for fn in _functions():
        assert np.allclose(np.asarray(first.functions[fn.name()](x0)), np.asarray(fn(x0)), rtol=1e-14, atol=0)

    def must_not_build():
        raise AssertionError("a cache hit must not build the functions")

    second, _ = compile_functions(must_not_build, names, b"key-1", "unit")
    assert second is not None and second.from_cache and second.library == first.library
    third, _ = compile_functions(_functions, names, b"key-2", "unit")  # another key: another library
    assert third is not None and third.library != first.library


def test_a_failing_compiler_returns_the_reason(tmp_path, monkeypatch):
    monkeypatch.setenv("REDUNDANCY_BENCH_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "false")
    result, reason = compile_functions(_functions, ["cache_test_f"], b"key-3", "unit")
    assert result is None and "failed" in reason
