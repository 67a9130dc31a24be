"""Shared fixtures: isolated shared-memory namespaces and the spec's data folder."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# A noisy 2-core machine: no per-example deadlines, a bounded number of examples.
settings.register_profile(
    "rinions", deadline=None, max_examples=200, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "rinions"))

_counter = itertools.count()


def _spec_data() -> Path:
    """The read-only test data: $RINIONS_SPEC_DATA, else shared/spec/data next to the
    repository or next to any folder above it (the first that exists)."""
    if os.environ.get("RINIONS_SPEC_DATA"):
        return Path(os.environ["RINIONS_SPEC_DATA"])
    parents = Path(__file__).resolve().parents[1:]
    candidates = [parent / "shared" / "spec" / "data" for parent in parents]
    return next((c for c in candidates if c.is_dir()), candidates[1])


SPEC_DATA = _spec_data()


def unique_prefix(tag: str = "t") -> str:
    """A segment-name prefix no other test or process uses."""
    return f"{tag}{os.getpid()}x{next(_counter)}_"


@pytest.fixture
def shm_prefix() -> str:
    """A fresh prefix; leftovers of it in /dev/shm are removed after the test."""
    prefix = unique_prefix()
    yield prefix
    shm_dir = Path("/dev/shm")
    if shm_dir.is_dir():
        for leftover in shm_dir.glob(prefix + "*"):
            leftover.unlink(missing_ok=True)


@pytest.fixture
def spec_data() -> Path:
    if not SPEC_DATA.is_dir():
        pytest.skip(f"spec data folder not found at {SPEC_DATA}: put shared/spec/data next to "
                    "the checkout or point RINIONS_SPEC_DATA at it")
    return SPEC_DATA


@pytest.fixture
def nats_server(tmp_path):
    """A real nats-server (with JetStream) for one test (tests/cluster_support.py)."""
    from cluster_support import NatsServer

    server = NatsServer(tmp_path).start()
    try:
        yield server
    finally:
        server.stop()


def require_c(feature: str) -> None:
    """Skip a C-engine test where the core is not built; in CI (CI=true) fail instead."""
    from rinions import _native

    if _native.available(feature):
        return
    message = f"C core without {feature} (python csrc/build_ffi.py)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{message}: CI must build and test the C engines")
    pytest.skip(message)


@pytest.fixture(scope="module", params=("c", "python"))
def codec(request: pytest.FixtureRequest):
    """The wire codec of each engine: a module's tests run once with C, once with Python."""
    from rinions.net import codec as wire_codec

    if request.param == "c":
        require_c("codec")
    return wire_codec.for_engine(request.param)


@pytest.fixture(scope="module", params=("c", "python"))
def client_engine(request: pytest.FixtureRequest) -> str:
    """Run a module's client tests once with the C receive path and once with Python's:
    the clients that tests/client_support.py makes get this engine."""
    import client_support

    if request.param == "c":
        require_c("client")
    with client_support.engine_for_clients(request.param):
        yield request.param


#: Skips that are facts of the platform, not of a broken or missing build; their reason starts so.
PLATFORM_SKIP = "platform:"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):  # noqa: ANN201
    """In CI (``CI=true``) a skip hides breakage (a C core that did not build, a missing mingw or
    wine, missing spec data): it fails instead, unless its reason starts with ``platform:``."""
    outcome = yield
    report = outcome.get_result()
    if not (os.environ.get("CI") and report.skipped) or hasattr(report, "wasxfail"):
        return
    longrepr = report.longrepr
    reason = str(longrepr[-1]) if isinstance(longrepr, tuple) else str(longrepr)
    if reason.removeprefix("Skipped: ").startswith(PLATFORM_SKIP):
        return
    report.outcome = "failed"
    report.longrepr = f"skipped in CI, which must run every test: {reason}"
