"""What a test does when something CI provides is missing: fail in CI, skip elsewhere."""

from __future__ import annotations

import os

import pytest


def skip_or_fail_in_ci(message: str) -> None:
    """Skip the test with ``message``; fail it instead in CI (``CI=true``, as ``.ci/run`` sets it).

    CI installs every dependency: there a missing tool (lanelet2, the browser) is a broken set-up, which a skip
    would hide (the tests that need it would pass by not running). The shared data folder is not one of them: it
    comes from outside the project, so its absence skips even in CI (``conftest.shared_data_dir``).

    Parameters
    ----------
    message : str
        What is missing and where it was looked for.
    """
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message)
    pytest.skip(message)
