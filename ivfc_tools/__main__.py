"""``python -m ivfc_tools`` runs the ``ivfc`` command."""
from .cli import main

if __name__ == "__main__":  # spawned worker processes re-import this module as __mp_main__
    main(prog_name="ivfc")
