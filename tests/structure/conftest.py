"""The compiled core's private test hooks (a deliberate panic, a cancellable spin, each error
variant, an array checksum) exist only in a build with the `test-hooks` cargo feature, which
scripts/test.sh installs; a published wheel lacks them and the tests that need them skip, unless
FOCUS_RS_REQUIRE_TEST_HOOKS=1 (set by scripts/test.sh) turns the skip into a failure."""

import os

import pytest

import focus_rs


@pytest.fixture
def core_hooks():
    """`focus_rs._core` when it was built with the test hooks."""
    core = focus_rs._core
    if hasattr(core, "_spin_for_tests"):
        return core
    message = "focus_rs._core was built without the test-hooks feature"
    if os.environ.get("FOCUS_RS_REQUIRE_TEST_HOOKS") == "1":
        pytest.fail(message)
    pytest.skip(message)
