"""The priors a render uses are the ones their manifest describes: each consensus mesh's SHA-256 against the hash
``PRIORS/manifest.json`` records for it (checked once per run; a mixed or edited PRIORS is refused)."""
from __future__ import annotations

from pathlib import Path

from ..fsutil import file_sha256
from .store import PriorStoreError, consensus_file, load_manifest


def verify_consensus(priors_dir, categories) -> None:
    """PriorStoreError (one line naming the file) if the manifest is not a priors manifest, lacks a category, or a
    category's consensus file differs from its recorded hash. A priors folder without a manifest (made by hand) is
    not checked here."""
    priors_dir = Path(priors_dir)
    man = priors_dir / "manifest.json"
    if not man.is_file():
        return
    m = load_manifest(priors_dir)
    cats = m.get("categories") if isinstance(m, dict) else None
    if not isinstance(cats, dict):
        raise PriorStoreError(f"{man}: not a priors manifest (no 'categories' object)")
    for c in sorted(categories):
        p = consensus_file(priors_dir, c)
        if p is None:
            continue  # load_consensus reports it
        want = (cats.get(c) or {}).get("files", {}).get(p.name) if isinstance(cats.get(c), dict) else None
        if want is None:
            raise PriorStoreError(f"{man}: records no hash for {c}/{p.name} (priors from another build?)")
        if file_sha256(p) != want:
            raise PriorStoreError(f"{p}: differs from the hash in {man} (priors of two builds mixed, or edited); "
                                  "rebuild with ivfc build-prior")
