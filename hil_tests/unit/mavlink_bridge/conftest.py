"""Fixtures of the bridge unit tests."""
from __future__ import annotations

import pytest

from mavlink_bridge import open_link


@pytest.fixture
def pair():
    """A udpin link (system 250) and a udpout link (system 1) sending to it, on loopback."""
    a = open_link("udpin:127.0.0.1:0", sysid=250, compid=1)
    b = open_link(f"udpout:127.0.0.1:{a.local_port}", sysid=1, compid=1)
    yield a, b
    a.close()
    b.close()
