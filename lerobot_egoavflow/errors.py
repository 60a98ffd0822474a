"""The one error type for unusable input files: it names the episode, the file, the field and the reason."""

from __future__ import annotations


class RawFormatError(ValueError):
    """A raw episode (or the board file) cannot be used; the message names episode, file, field, reason."""

    def __init__(self, episode: str | None, file: str, field: str, reason: str):
        self.episode = episode
        self.file = file
        self.field = field
        self.reason = reason
        where = f"episode '{episode}': " if episode is not None else ""
        super().__init__(f"{where}{file}: {field}: {reason}")
