"""Shared test set-up: results go to a temporary folder, plots use Agg."""

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True)
def _results_in_tmp(tmp_path_factory, monkeypatch):
    """Every test writes run folders under its own temporary results root."""
    root = tmp_path_factory.mktemp("results")
    monkeypatch.setenv("OPTIKIT_RESULTS", str(root))
    yield root
