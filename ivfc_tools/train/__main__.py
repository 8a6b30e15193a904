"""``python -m ivfc_tools.train ARGS`` = ``ivfc train ARGS``: the entry point of a torchrun launch
(``torchrun --nproc-per-node N -m ivfc_tools.train --shards ... --out RUN``), one process per rank."""
from .cli import train

if __name__ == "__main__":
    train(prog_name="python -m ivfc_tools.train")
