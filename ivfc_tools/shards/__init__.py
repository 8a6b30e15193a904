"""The on-disk sample format: EXR maps, tar shards of samples, the deflate choice."""
