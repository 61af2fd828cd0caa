"""Shared fixtures: one Anny body model per test session (its cache is built by `refu-setup`)."""

import pytest


@pytest.fixture(scope="session")
def anny_body():
    from refu.body.anny_backend import AnnyBody

    return AnnyBody(verbose=True)
