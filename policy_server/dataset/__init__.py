"""MCAP episodes -> 100 Hz training samples with DABI, image matching by time, a content-keyed cache and a
split by episode. See episodes.py. Imports no Zenoh."""

from .episodes import (
    DatasetError,
    Episode100,
    Signals1k,
    content_key,
    load_episodes,
    load_signals,
    normalization_stats,
    split_by_episode,
)

__all__ = [
    "DatasetError",
    "Episode100",
    "Signals1k",
    "content_key",
    "load_episodes",
    "load_signals",
    "normalization_stats",
    "split_by_episode",
]
