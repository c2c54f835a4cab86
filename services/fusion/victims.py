"""When the camera cannot see: LiDAR-only objects, and which of them may be people.

Paper 000 (Table 2) finds that at night and in smoke the camera neither detects nor
localizes, while the 3D LiDAR still does. The camera is treated as blind when vision marks
the frame with one of ``degraded_reasons`` (``dark``, ``smoke``) or when no frame is paired
with the scan; every cluster then becomes a LiDAR-only object, and a cluster whose size
fits a person standing or lying is flagged as a possible victim with the shape's
confidence (the camera's person score is not available to back it).

Deliberately beyond paper 000 (which labels clusters only from camera boxes): where the
camera is fine and saw the cluster but found no person, a person-shaped cluster is still a
possible victim, its confidence scaled by ``unconfirmed_victim_factor`` (0 restores the
paper's rule). Detectors miss people who are small, far, partly buried or lying in odd
poses, and for a rescue a missed person costs more than a second look.

Because of that, a possible victim is not yet a victim a commander should send rescuers
to: :class:`VictimMap` keeps each place where a person was seen, gathers the evidence of
every scan on it (:class:`VictimTrack`) and decides its state, candidate → confirmed, or
withdrawn when later views contradict it (the rules and why: :meth:`VictimTrack.state`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from common.messages import Box2D, Detections, FusedObject, Source, VictimEvidence, VictimState
from services.fusion.params import FusionParams
from services.fusion.shapes import Shape

#: Sightings a victim track keeps for its recent share (``withdraw_window`` is at most this).
RECENT_KEPT = 256
#: Places kept at most; beyond, the oldest never reported go first.
MAX_PLACES = 2000
#: Evidence lists its sources in this order.
SOURCE_ORDER: tuple[Source, ...] = ("camera", "lidar3d", "lidar2d")


def camera_state(detections: Detections | None) -> str:
    """``ok``, ``no_frame``, or the quality reason (``dark``, ``smoke``, ``blur``)."""
    if detections is None:
        return "no_frame"
    q = detections.quality
    return q.reason if q.degraded and q.reason else "ok"


def camera_usable(state: str, params: FusionParams) -> bool:
    """Whether detections of a frame in this state are trusted."""
    return state != "no_frame" and state not in params.degraded_reasons


def possible_victim(shape: Shape, params: FusionParams, factor: float = 1.0) -> tuple[bool, float]:
    """(flag, confidence) of a LiDAR-only possible victim; 0 if the shape is not a person's.

    ``factor`` scales the shape's confidence (below 1 where the camera looked and saw no one).
    """
    conf = shape.confidence * factor if shape.is_person else 0.0
    return conf > 0.0 and conf >= params.victim_min_confidence, conf


@dataclass
class Sighting:
    """What one scan said about a place where a victim may be (from an observation)."""

    position: np.ndarray  # site frame, 3
    person: bool  # a person box or a person-shaped cluster
    camera_agrees: bool  # a person box matched with a 3D cluster
    clear_miss: bool  # a usable camera this sure to box a person boxed none
    sources: Sequence[str]
    shape: str
    height: float  # the cluster's top above the ground (0: no cluster)
    detector_label: str | None
    detector_score: float | None
    distance: float
    robot_xy: tuple[float, float]
    obj: FusedObject
    image_box: Box2D | None = None
    looked: float = math.nan  # the person model's best score on a crop of its cluster (NaN: none)


@dataclass
class VictimTrack:
    """One place where a victim may be, the evidence gathered on it, and the state last
    reported for it.

    Why each rule: one scan can make a person out of a cabinet's edge or the end of a
    locker (measured on the synthetic site: those places look person-shaped in a minority
    of their scans, a person in most); a detector box with a cluster behind it, or the same
    shape from several places along the robot's path, is what a rescuer can trust; a
    candidate whose recent, usually closer views no longer show a person is withdrawn. A
    standing shape whose top, seen from within ``close_range``, stays below
    ``standing_min_height`` is furniture (a cabinet, a coat rack's lower part), not an adult
    standing: the ring pattern of a far scan cuts heights short, a near one does not.
    """

    id: int
    position: np.ndarray  # site frame: the mean of its person sightings
    positions: int = 0  # person sightings in the mean
    sightings: int = 0
    person: int = 0
    camera_agreements: int = 0
    looks: int = 0  # close looks at its cluster (LiDAR-guided crops that held it)
    look_hits: int = 0  # of them, person-like (at least look_person_score)
    contradictions: int = 0
    sources: set[str] = field(default_factory=set)
    viewpoints: list[tuple[float, float]] = field(default_factory=list)
    recent: deque[bool] = field(default_factory=lambda: deque(maxlen=RECENT_KEPT))
    shape: str = ""
    detector_label: str | None = None
    detector_score: float | None = None
    nearest_m: float | None = None
    image: bytes | None = None
    image_score: float = 0.0
    reported: VictimState | None = None
    last: FusedObject | None = None  # the latest person sighting's object

    def add(self, s: Sighting, params: FusionParams) -> None:
        """Count one scan's sighting of the place. At a lying body's place, a floor-level
        obstacle shorter than a body is a piece of it, as the robot comes close and part
        of the body leaves the LiDAR's view: it neither agrees nor contradicts."""
        if self.fragment(s, params):
            return
        self.sightings += 1
        too_low = (s.shape == "person" and not s.camera_agrees and s.distance <= params.close_range
                   and s.height < params.standing_min_height)
        person = s.person and not s.clear_miss and not too_low
        self.person += person
        self.camera_agreements += s.camera_agrees
        if not math.isnan(s.looked):
            self.looks += 1
            self.look_hits += s.looked >= params.look_person_score
        self.contradictions += not person
        self.recent.append(person)
        if not s.person:
            return
        self.positions += 1
        self.position = self.position + (s.position - self.position) / self.positions
        if not person:
            return
        self.last = s.obj
        self.sources.update(s.sources)
        if s.shape:
            self.shape = s.shape
        self.nearest_m = s.distance if self.nearest_m is None else min(self.nearest_m, s.distance)
        if s.detector_score is not None and s.detector_score >= (self.detector_score or 0.0):
            self.detector_label, self.detector_score = s.detector_label, s.detector_score
        if all(math.dist(s.robot_xy, v) >= params.viewpoint_spacing for v in self.viewpoints):
            self.viewpoints.append(s.robot_xy)

    def fragment(self, s: Sighting, params: FusionParams) -> bool:
        """``s`` saw a floor-level piece shorter than a body where a body lies (see :meth:`add`)."""
        short = max(s.obj.box_size[:2]) < params.lying_min_length
        return (self.shape == "person_lying" and not s.person and s.shape == "obstacle" and not s.clear_miss
                and 0.0 < s.height <= params.lying_max_height and short)

    def share(self) -> float:
        return self.person / self.sightings if self.sightings else 0.0

    def recent_share(self, window: int) -> float:
        last = list(self.recent)[-window:]
        return sum(last) / len(last) if last else 0.0

    def state(self, params: FusionParams) -> VictimState | None:
        """The state the evidence supports now; None while the track is no candidate yet.

        A candidate needs ``min_hits`` person sightings that make up no less than
        ``withdraw_person_share`` of all. Confirmed needs ``confirm_person_share`` of them and
        either ``confirm_camera_hits`` person boxes a cluster agrees with, one sighting
        within ``close_range`` (farther, the detector boxes a person on a wall's or a
        collapse's few returns now and then: measured, three false victims 11–12 m away
        confirmed by two boxes each, whose share fell to 0.11–0.15 later), or
        ``confirm_scans`` person sightings from ``confirm_viewpoints`` places, one of them
        within ``close_range`` (``lying_close_range`` for a lying shape: far scans are sparse,
        a cabinet looks a person there and one or two rings on a pile look a body). Or,
        whatever the recent views, ``confirm_camera_many`` person boxes a cluster agreed with,
        from ``confirm_viewpoints`` places, one within ``close_range``, at
        ``confirm_camera_share``: a body close by falls apart into obstacle-sized pieces
        and one beside a coat rack merges with it, scans that count against the share
        (measured on the synthetic site: a lying person with 23 such boxes at share 0.61, a
        standing one with 73 at 0.54, withdrawn; the basement's end wall, boxed 12 times
        from 13 m, was at 0.48 then and 0.15 later).
        Withdrawn: the last ``withdraw_window`` sightings saw a person less than
        ``withdraw_person_share`` of the time; a withdrawn one returns only confirmed, and a
        confirmed one stays (a body seen from beside it, half out of view, no longer looks
        like one).
        """
        denied = self.camera_denies(params)
        if self.reported == "confirmed" and not (denied and self.camera_agreements == 0):
            return "confirmed"
        if denied:
            return "withdrawn" if self.reported is not None else None
        near_any = self.nearest_m is not None and self.nearest_m <= params.close_range
        if (self.camera_agreements >= params.confirm_camera_many and near_any
                and len(self.viewpoints) >= params.confirm_viewpoints
                and self.share() >= params.confirm_camera_share):
            return "confirmed"
        contradicted = (len(self.recent) >= params.withdraw_window
                        and self.recent_share(params.withdraw_window) < params.withdraw_person_share)
        camera_sure = self.camera_agreements >= params.confirm_camera_hits and near_any
        if contradicted:
            return "withdrawn" if self.reported is not None else None
        if self.person < params.min_hits or self.share() < params.withdraw_person_share:
            return self.reported if self.reported == "withdrawn" else None
        consistent = self.share() >= params.confirm_person_share
        near = params.lying_close_range if self.shape == "person_lying" else params.close_range
        by_lidar = (self.person >= params.confirm_scans and len(self.viewpoints) >= params.confirm_viewpoints
                    and self.nearest_m is not None and self.nearest_m <= near)
        if consistent and (camera_sure or by_lidar):
            return "confirmed"
        return "withdrawn" if self.reported == "withdrawn" else "candidate"

    def camera_denies(self, params: FusionParams) -> bool:
        """The camera looked at the place closely ``look_deny_min`` times or more and it
        looked person-like (``look_person_score``) in less than ``look_deny_share`` of them.
        One look says little of a body on the floor (the person model is surest of upright
        people), many do: on the synthetic site lying people looked person-like in 15–35 %
        of 20–58 looks, the rubble confirmed as a lying body in 1 of 72."""
        return self.looks >= params.look_deny_min and self.look_hits < params.look_deny_share * self.looks

    def evidence(self) -> VictimEvidence:
        return VictimEvidence(
            sources=[s for s in SOURCE_ORDER if s in self.sources], sightings=self.sightings,
            person_sightings=self.person, camera_agreements=self.camera_agreements,
            contradictions=self.contradictions, viewpoints=len(self.viewpoints), shape=self.shape,
            detector_label=self.detector_label, detector_score=self.detector_score,
            nearest_m=None if self.nearest_m is None else round(self.nearest_m, 3),
            image_score=round(self.image_score, 3),
        )


class VictimMap:
    """The places where victims may be, in the site frame, kept for the whole run.

    The object tracker follows clusters from scan to scan and loses them (a body split
    into two clusters, a person hidden for two seconds): its tracks fragment, and the
    evidence on one person with them. People needing rescue do not move much, so each scan's
    person sightings are assigned one-to-one (Hungarian on bird's-eye distance, within
    ``victim_gate``) to the places known, a place with no person sighting in a scan gets
    the nearest other object within ``contradict_gate`` as a contradiction (something else
    right where the person would be; a cluster that merged the person with a wall or a
    pile lies farther off), and a person sighting far from every place starts a new one.
    """

    def __init__(self, params: FusionParams) -> None:
        self.params = params
        self.places: list[VictimTrack] = []
        self._next_id = 1

    def reset(self) -> None:
        self.places = []

    def update(self, sightings: Sequence[Sighting]) -> list[VictimTrack]:
        """One scan's sightings; returns the places they touched."""
        gate = self.params.victim_gate
        people = [s for s in sightings if s.person]
        others = [s for s in sightings if not s.person]
        touched: dict[int, VictimTrack] = {}
        taken: list[int] = []
        if people and self.places:
            d = _distances([s.position for s in people], [v.position for v in self.places])
            rows, cols = linear_sum_assignment(np.where(d <= gate, d, 1e6))
            for r, c in zip(rows, cols, strict=True):
                if d[r, c] <= gate:
                    self.places[c].add(people[r], self.params)
                    touched[c] = self.places[c]
                    taken.append(r)
        for r, s in enumerate(people):
            if r in taken:
                continue
            if self.places and _distances([s.position], [v.position for v in self.places]).min() <= gate:
                continue  # a second piece of a place seen this scan
            place = VictimTrack(self._next_id, np.asarray(s.position, dtype=np.float64).copy())
            self._next_id += 1
            place.add(s, self.params)
            self.places.append(place)
            touched[len(self.places) - 1] = place
        if others:
            pos = [s.position for s in others]
            for c, place in enumerate(self.places):
                if c in touched:
                    continue
                d = _distances([place.position], pos)[0]
                j = int(d.argmin())
                if d[j] <= self.params.contradict_gate:
                    place.add(others[j], self.params)
                    touched[c] = place
        if len(self.places) > MAX_PLACES:
            kept = [v for v in self.places if v.reported is not None]
            rest = [v for v in self.places if v.reported is None]
            self.places = kept + rest[len(self.places) - MAX_PLACES:]
        return list(touched.values())


def _distances(a: Sequence[np.ndarray], b: Sequence[np.ndarray]) -> np.ndarray:
    """Bird's-eye distances, len(a) × len(b)."""
    pa, pb = np.array(a, dtype=np.float64)[:, :2], np.array(b, dtype=np.float64)[:, :2]
    return np.asarray(np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2))
