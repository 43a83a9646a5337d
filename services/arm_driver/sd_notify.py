"""Moved to common/sd_notify.py (every service speaks sd_notify now); kept so old imports still work."""

from common.sd_notify import Heartbeat, Notifier

__all__ = ["Heartbeat", "Notifier"]
