"""Episode data: the episode-log schema (DESIGN.md seam 3) and its append-only, crash-safe store."""

from atomlib.data.schema import COLUMNS, SCHEMA_VERSION, Column, column_names, episode_log_schema, make_row
from atomlib.data.store import EpisodeLog, read_episode_log

__all__ = ["COLUMNS", "SCHEMA_VERSION", "Column", "EpisodeLog", "column_names", "episode_log_schema", "make_row",
           "read_episode_log"]
