"""Errors raised by rasterkit, each naming where the bad input is."""

from __future__ import annotations


class RasterkitError(Exception):
    """Base class of every error rasterkit raises on purpose."""


class RasterkitWarning(UserWarning):
    """Base class of the warnings rasterkit gives on purpose (the commands print them as
    one ``warning: ...`` line)."""


class RecordError(RasterkitError):
    """A record that cannot be used: corrupt, truncated, missing a feature, bad values.

    ``source`` is the shard path or URL and ``index`` the record's position in it
    (0-based), so a user can find the record again.
    """

    def __init__(self, message: str, source: str | None = None, index: int | None = None):
        self.reason = message
        self.source = source
        self.index = index
        where = ""
        if source is not None:
            where = f"{source}"
            if index is not None:
                where += f" record {index}"
            where += ": "
        super().__init__(where + message)

    def at(self, source: str, index: int | None) -> RecordError:
        """The same error, located in ``source`` at record ``index``."""
        return type(self)(self.reason, source, index)


class CorruptRecordError(RecordError):
    """The TFRecord framing is broken: bad CRC, truncated length or payload."""


class StoreError(RasterkitError):
    """A zarr store that is missing, of another format version, or inconsistent."""


class StoreExistsError(StoreError):
    """The output store exists and neither overwriting nor resuming it was asked for.

    ``url`` names it, so that a command line can say so in its own words (its flags)."""

    def __init__(self, message: str, url: str):
        super().__init__(message)
        self.url = url


class AccessError(RasterkitError):
    """A path or URL that exists perhaps, but cannot be read or written (permissions,
    credentials, network): one clear line instead of a traceback or retries."""


class LayerError(RasterkitError):
    """A layer that cannot be found, loaded or configured."""
