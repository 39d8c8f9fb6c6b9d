"""The suite's own guard: under CI a missing dev-extra module fails the run, not a skip."""

import conftest
import pytest


def test_ci_refuses_to_run_without_the_dev_extra(monkeypatch):
    monkeypatch.setattr(conftest, "DEV_MODULES", ("svm_jax", "no_such_module_for_svm_jax"))
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.UsageError, match="no_such_module_for_svm_jax"):
        conftest.pytest_configure(None)
    monkeypatch.setenv("CI", "false")  # a developer's machine: the tests skip instead
    conftest.pytest_configure(None)
    monkeypatch.setattr(conftest, "DEV_MODULES", ("svm_jax",))
    monkeypatch.setenv("CI", "true")
    conftest.pytest_configure(None)
