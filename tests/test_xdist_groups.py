"""Under the fast lane's xdist (`--dist loadgroup`, tests/conftest.py), the tests that share a module's fixture
run in one worker, so the fixture is computed once, not once per worker."""

from __future__ import annotations

import os

import pytest

_SEEN: list[str] = []


@pytest.fixture(scope="module")
def once():
    _SEEN.append(os.environ.get("PYTEST_XDIST_WORKER", ""))
    return len(_SEEN)


@pytest.mark.parametrize("k", range(6))
def test_a_module_fixture_is_computed_once_in_one_worker(request, once, k):
    # The controller chose loadgroup: a worker sends group names only with its own `loadgroup` option set,
    # which it does not get from the command line (conftest passes it on); without it xdist spread these
    # six tests over both workers and the fixture ran in each.
    if os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get("_MWOV_TEST_LOADGROUP") == "1":
        assert request.config.option.loadgroup is True
        assert [m.args[0] for m in request.node.iter_markers("xdist_group")] == ["test_xdist_groups.py"]
    assert once == 1 and len(set(_SEEN)) == 1
