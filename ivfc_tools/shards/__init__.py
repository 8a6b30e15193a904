"""The on-disk sample format: EXR maps, the sample JSON, tar shards of samples (writer, reader), the deflate choice."""
from ..errors import IvfcError


class ShardError(IvfcError, OSError):
    """A shard or sample that cannot be written or read; ``str(e)`` is one line naming the file."""
