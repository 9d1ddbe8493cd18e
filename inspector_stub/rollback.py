"""No rollback (issue 20 part 5): the newest bundle an Inspector accepted, kept across restarts.

An Explorer's handover state draws a random `run_epoch` when it starts a history of versions
(schema 1.4) and keeps it across its own restarts, so within one epoch versions only grow. A
genuine signed bundle of an older run that reused the mission id (recorded off the air, say)
would otherwise be accepted again by an Inspector that restarted and forgot what it had seen.
The Inspector therefore records, per (mission, signing key), the newest bundle it accepted and
refuses anything older, counted as `rollback`:

- same epoch: a lower `bundle_version` is older (the same version again is a re-delivery, fine);
- another epoch: the bundle is another run's; it is older when its `created_ns` is not later
  than the recorded one (an Explorer whose state was wiped starts a new epoch, later in time).

`max_age_s` (optional) also refuses a bundle created longer ago than that, counted as
`stale_bundle`: it needs the two robots' clocks within that bound of each other.

`RollbackGuard` is pure; `load` / `save` are its file edges (an atomic JSON file in OUT).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from pydantic import BaseModel, Field, ValidationError

from explorer.files import write_atomic
from explorer.handover.bundle import is_newer  # noqa: F401 (the order the guard keeps; re-exported)
from schema.messages import HandoverBundle

log = logging.getLogger(__name__)

UNSIGNED = "unsigned"  # the record's key where bundles are not signed


class AcceptedBundle(BaseModel):
    """The newest bundle accepted from one signer of one mission."""

    mission_id: str
    key_id: str = Field(description="the signing key's id (`SignedBundle.key_id`), or 'unsigned'")
    explorer_id: str
    run_epoch: str
    bundle_version: int
    created_ns: int


class AcceptedBundles(BaseModel):
    """The file's content: one record per (mission, key_id)."""

    records: list[AcceptedBundle] = Field(default_factory=list)


class RollbackGuard:
    """Refuses bundles older than the newest accepted one of the same mission and signer."""

    def __init__(self, accepted: AcceptedBundles | None = None, max_age_s: float | None = None):
        self.max_age_s = max_age_s
        self._records = {(r.mission_id, r.key_id): r for r in (accepted or AcceptedBundles()).records}

    def refusal(self, bundle: HandoverBundle, key_id: str, now_ns: int) -> tuple[str, str] | None:
        """(reason, detail) when `bundle`, signed by `key_id`, must be refused, else None."""
        if self.max_age_s is not None and now_ns - bundle.created_ns > self.max_age_s * 1e9:
            age_s = (now_ns - bundle.created_ns) / 1e9
            return (
                "stale_bundle",
                f"v{bundle.bundle_version} was created {age_s:.0f} s ago (bound {self.max_age_s:g} s)",
            )
        seen = self._records.get((bundle.mission_id, key_id))
        if seen is None:
            return None
        if bundle.run_epoch == seen.run_epoch:
            if bundle.bundle_version < seen.bundle_version:
                return (
                    "rollback",
                    f"v{bundle.bundle_version} of epoch {bundle.run_epoch!r}; v{seen.bundle_version} was accepted",
                )
        elif bundle.created_ns <= seen.created_ns:
            return (
                "rollback",
                f"v{bundle.bundle_version} of epoch {bundle.run_epoch!r}, created before epoch {seen.run_epoch!r}'s "
                f"v{seen.bundle_version} that was accepted",
            )
        return None

    def accept(self, bundle: HandoverBundle, key_id: str) -> bool:
        """Record `bundle` as the newest of its signer (the caller checked `refusal` first);
        True when the record changed (and should be saved)."""
        key = (bundle.mission_id, key_id)
        seen = self._records.get(key)
        if seen is not None and (seen.run_epoch, seen.bundle_version) == (bundle.run_epoch, bundle.bundle_version):
            return False
        self._records[key] = AcceptedBundle(
            mission_id=bundle.mission_id,
            key_id=key_id,
            explorer_id=bundle.explorer_id,
            run_epoch=bundle.run_epoch,
            bundle_version=bundle.bundle_version,
            created_ns=bundle.created_ns,
        )
        return True

    def accepted(self) -> AcceptedBundles:
        return AcceptedBundles(records=sorted(self._records.values(), key=lambda r: (r.mission_id, r.key_id)))


def load(path: Path) -> AcceptedBundles:
    """The records in `path`; none when it does not exist. A file that does not parse is an
    error, not an empty record: forgetting it would re-open the rollback it guards against."""
    if not path.exists():
        return AcceptedBundles()
    try:
        return AcceptedBundles.model_validate(json.loads(path.read_bytes()))
    except (ValueError, ValidationError) as exc:
        raise ValueError(f"{path} is not a record of accepted bundles ({exc}); move it away to start afresh") from None


def save(path: Path, accepted: AcceptedBundles) -> None:
    write_atomic(path, (accepted.model_dump_json(indent=1) + "\n").encode())
