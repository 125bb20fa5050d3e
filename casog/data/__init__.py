"""Episodes on disk and the transitions offline RL trains on."""

from casog.data.dataset import Dataset, load_dataset
from casog.data.episode import (
    Episode,
    EpisodeFormatError,
    check_episode,
    episode_bytes,
    load_episode,
    save_episode,
)
from casog.data.transitions import Transitions

__all__ = [
    "Dataset",
    "Episode",
    "EpisodeFormatError",
    "Transitions",
    "check_episode",
    "episode_bytes",
    "load_dataset",
    "load_episode",
    "save_episode",
]
