"""Typed events and request/reply messages shared by every SteerPoser service."""
from schemas.events import *  # noqa: F401,F403
from schemas.events import EVENT_TYPES, Event, EventBase, EventError, parse_event  # noqa: F401
