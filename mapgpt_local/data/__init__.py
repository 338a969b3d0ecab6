"""Episodes and the R2R / REVERIE loaders."""

from .episodes import Episode
from .datasets import DataDir, default_data_dir, demo_data_dir, load_episodes
from .sampling import sample_episodes, shard_episodes, shard_of

__all__ = ["DataDir", "Episode", "default_data_dir", "demo_data_dir", "load_episodes", "sample_episodes",
           "shard_episodes", "shard_of"]
