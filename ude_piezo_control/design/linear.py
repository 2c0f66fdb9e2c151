"""Moved to `ude_piezo_control.analysis.linear` (the bag analysis needs it, and design is a layer
above analysis); this name stays for callers of earlier versions."""

from ..analysis.linear import *  # noqa: F403
