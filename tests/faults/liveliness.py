"""Waiting for a killed service's liveliness token to go (the router drops it when the
session's TCP link closes; a restarted service must not be mistaken for the old one)."""
import time


def wait_gone(bus, service: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while bus.is_alive(service) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not bus.is_alive(service), f"{service} still alive {timeout}s after its kill"
