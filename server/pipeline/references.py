"""Reference images for stabilisation: chains to the master, accumulated rotation and its uncertainty.

Seed 002 sect. 3.2: appearance changes with seasons and light, so images cannot always be compared with the
first (master) frame; inliers decay, and fall faster the further apart the times of day. So an image may be
stabilised against an intermediate reference whose rotation to the master is known, and the rotations are
chained. Each link adds its own random error (the seed warns that frequent re-referencing accumulates it),
so the chain keeps the first-order covariance of the accumulated rotation.

Conventions: a rotation R_a->b maps bearings of camera attitude a to bearings of attitude b (b_b = R b_a),
which is the `rotation` of `stabilise(reference=b, image=a)`. Covariances are of the rotation vector w of a
left perturbation R = exp(w) R_hat, in radians squared, as `refine_rotation` returns them.
All functions are pure; the server stores `ReferenceSet.to_dict()`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from datetime import datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.versions import document_version

Array = NDArray[np.float64]
REFERENCES_FORMAT_VERSION = 1


@dataclass(frozen=True)
class Reference:
    """One reference image of a camera, with its rotation to the master and that rotation's covariance."""

    id: str
    captured_utc: datetime
    rotation_to_master: Array = field(repr=False)
    covariance_rad2: Array = field(repr=False)
    parent_id: str | None = None
    depth: int = 0
    inliers_at_creation: int = 0

    @property
    def sigma_deg(self) -> tuple[float, float, float]:
        """One-sigma uncertainty of the accumulated rotation about x, y, z (degrees)."""
        s = np.degrees(np.sqrt(np.clip(np.diag(self.covariance_rad2), 0.0, None)))
        return float(s[0]), float(s[1]), float(s[2])


def compose(r_parent_to_master: Array, cov_parent: Array, r_child_to_parent: Array, cov_child: Array,
            ) -> tuple[Array, Array]:
    """Chain R_c->m = R_p->m R_c->p; first-order covariance cov_p + R_p->m cov_c R_p->m^T."""
    r = r_parent_to_master @ r_child_to_parent
    cov = cov_parent + r_parent_to_master @ cov_child @ r_parent_to_master.T
    return r, cov


def master_reference(ref_id: str, captured_utc: datetime, inliers: int = 0) -> Reference:
    """The master: rotation identity, no uncertainty (its exterior orientation defines the attitude)."""
    return Reference(ref_id, captured_utc, np.eye(3), np.zeros((3, 3)), None, 0, inliers)


def child_reference(parent: Reference, ref_id: str, captured_utc: datetime, rotation_to_parent: Array,
                    covariance_rad2: Array, inliers: int) -> Reference:
    """A new intermediate reference measured against parent."""
    r, cov = compose(parent.rotation_to_master, parent.covariance_rad2, np.asarray(rotation_to_parent, float),
                     np.asarray(covariance_rad2, float))
    return Reference(ref_id, captured_utc, r, cov, parent.id, parent.depth + 1, inliers)


def to_master(ref: Reference, rotation_to_ref: Array, covariance_rad2: Array) -> tuple[Array, Array]:
    """Rotation (and covariance) of an image to the master, from its stabilisation against ref."""
    return compose(ref.rotation_to_master, ref.covariance_rad2, np.asarray(rotation_to_ref, float),
                   np.asarray(covariance_rad2, float))


def time_of_day_gap_min(a: datetime, b: datetime) -> float:
    """Circular difference of the times of day, minutes (0..720)."""
    ma = a.hour * 60 + a.minute + a.second / 60.0
    mb = b.hour * 60 + b.minute + b.second / 60.0
    d = abs(ma - mb) % 1440.0
    return min(d, 1440.0 - d)


@dataclass(frozen=True)
class SelectionPolicy:
    """How references are ranked and when a new one is proposed."""

    max_time_of_day_gap_min: float = 90.0
    max_sigma_deg: float = 0.002
    decay_fraction: float = 0.5
    min_inliers: int = 60
    recent_epochs: int = 3


@dataclass(frozen=True)
class ReferenceSet:
    """All references of one camera; the master first."""

    camera: str
    references: tuple[Reference, ...]

    def by_id(self, ref_id: str) -> Reference:
        """The reference with an id."""
        for r in self.references:
            if r.id == ref_id:
                return r
        raise KeyError(f"camera '{self.camera}' has no reference '{ref_id}'")

    def chain(self, ref_id: str) -> list[Reference]:
        """The chain from the master down to a reference."""
        out = [self.by_id(ref_id)]
        while out[-1].parent_id is not None:
            out.append(self.by_id(out[-1].parent_id))
        return out[::-1]

    def with_reference(self, ref: Reference) -> ReferenceSet:
        """A new set with one more reference (its parent must be in the set)."""
        if any(r.id == ref.id for r in self.references):
            raise ValueError(f"reference '{ref.id}' already exists")
        if ref.parent_id is not None:
            self.by_id(ref.parent_id)
        return replace(self, references=(*self.references, ref))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary carrying the format version."""
        return {
            "format_version": REFERENCES_FORMAT_VERSION,
            "camera": self.camera,
            "references": [
                {"id": r.id, "captured_utc": r.captured_utc.isoformat(), "parent_id": r.parent_id,
                 "depth": r.depth, "inliers_at_creation": r.inliers_at_creation,
                 "rotation_to_master": r.rotation_to_master.tolist(),
                 "covariance_rad2": r.covariance_rad2.tolist(), "sigma_deg": list(r.sigma_deg)}
                for r in self.references
            ],
        }

    @staticmethod
    def from_dict(d: dict[str, Any], source: str = "references") -> ReferenceSet:
        """Inverse of to_dict; refuses files written by a newer version."""
        document_version(d, source, REFERENCES_FORMAT_VERSION)
        refs = tuple(
            Reference(r["id"], datetime.fromisoformat(r["captured_utc"]), np.array(r["rotation_to_master"], float),
                      np.array(r["covariance_rad2"], float), r["parent_id"], int(r["depth"]),
                      int(r["inliers_at_creation"]))
            for r in d["references"]
        )
        return ReferenceSet(str(d["camera"]), refs)


def rank_references(refs: ReferenceSet, captured_utc: datetime, policy: SelectionPolicy) -> list[Reference]:
    """References to try for an image, best first.

    Same time of day first (seed 002 Fig. 4: inliers fall with the time-of-day gap): references within the
    policy's gap come first, ordered by accumulated uncertainty (the master, with none, wins ties), then by
    time-of-day gap, then by recency; references beyond the gap or the uncertainty limit follow, closest time
    of day first.
    """

    def key(r: Reference) -> tuple[int, float, float, float]:
        gap = time_of_day_gap_min(r.captured_utc, captured_utc)
        sigma = max(r.sigma_deg)
        good = gap <= policy.max_time_of_day_gap_min and sigma <= policy.max_sigma_deg
        age_s = abs((captured_utc - r.captured_utc).total_seconds())
        if good:
            return 0, round(sigma, 6), gap, age_s
        return 1, gap, sigma, age_s

    return sorted(refs.references, key=key)


@dataclass(frozen=True)
class EpochOutcome:
    """What stabilisation gave for one epoch: against which reference, inliers, verdict, rotation."""

    epoch_id: str
    captured_utc: datetime
    reference_id: str
    verdict: str
    inliers: int
    rotation_to_reference: Array = field(repr=False)
    covariance_rad2: Array = field(repr=False)


@dataclass(frozen=True)
class Proposal:
    """A suggested new intermediate reference, for an operator to promote."""

    epoch_id: str
    parent_id: str
    reason: str
    captured_utc: datetime
    inliers: int


def propose_reference(refs: ReferenceSet, history: list[EpochOutcome], policy: SelectionPolicy,
                      ) -> Proposal | None:
    """Propose a new reference when inliers against the current references decay.

    Trigger: over the last `recent_epochs` accepted epochs against a reference, the median inlier count fell
    below `decay_fraction` of what that reference had at creation, or below `min_inliers`. Candidate: the
    latest accepted epoch (its appearance is the current one), parented to the reference it was measured
    against, unless the resulting accumulated sigma would exceed the policy limit.
    """
    accepted = [h for h in history if h.verdict == "ok"]
    if not accepted:
        return None
    latest = max(accepted, key=lambda h: h.captured_utc)
    ref = refs.by_id(latest.reference_id)
    recent = sorted((h for h in accepted if h.reference_id == ref.id), key=lambda h: h.captured_utc)
    recent = recent[-policy.recent_epochs:]
    if len(recent) < policy.recent_epochs:
        return None
    median = float(np.median([h.inliers for h in recent]))
    base = ref.inliers_at_creation
    reason = ""
    if median < policy.min_inliers:
        reason = f"median inliers {median:.0f} < {policy.min_inliers} against reference '{ref.id}'"
    elif base > 0 and median < policy.decay_fraction * base:
        reason = (f"median inliers {median:.0f} fell below {policy.decay_fraction:.0%} of the "
                  f"{base} reference '{ref.id}' had")
    if not reason:
        return None
    if any(r.id == latest.epoch_id for r in refs.references):
        return None
    _, cov = to_master(ref, latest.rotation_to_reference, latest.covariance_rad2)
    sigma = float(np.degrees(math.sqrt(max(0.0, float(np.max(np.diag(cov)))))))
    if sigma > policy.max_sigma_deg:
        reason += f"; but the chain would reach sigma {sigma:.4f} deg > {policy.max_sigma_deg}: re-survey"
    return Proposal(latest.epoch_id, ref.id, reason, latest.captured_utc, latest.inliers)


def promote(refs: ReferenceSet, proposal: Proposal, history: list[EpochOutcome]) -> ReferenceSet:
    """The operator's decision: the proposed epoch becomes a reference chained to its parent."""
    match = [h for h in history if h.epoch_id == proposal.epoch_id and h.reference_id == proposal.parent_id]
    if not match:
        raise ValueError(f"epoch '{proposal.epoch_id}' was not stabilised against '{proposal.parent_id}'")
    h = match[-1]
    child = child_reference(refs.by_id(proposal.parent_id), proposal.epoch_id, h.captured_utc,
                            h.rotation_to_reference, h.covariance_rad2, h.inliers)
    return refs.with_reference(child)

