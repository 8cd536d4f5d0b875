"""SemanticKITTI: its label ids, their map to RELLIS-3D ids, and its evaluation groups.

SemanticKITTI labels (``label & 0xFFFF``) use the dataset's raw ids (``semantic-kitti.yaml``):
0 unlabelled, 1 outlier, 10 car, ... 259 moving-other-vehicle. The service speaks RELLIS-3D ids,
so every SemanticKITTI id is mapped once, here (:data:`TO_RELLIS`), for fitting; the
evaluation protocol ``--ontology semantickitti`` (SPEC) maps the *predictions* the other way
into three groups (:data:`EVAL_GROUPS`).

The map, and why:

=================================================  =====================================
SemanticKITTI                                      RELLIS-3D
=================================================  =====================================
0 unlabelled, 1 outlier                            0 void (not learned, not scored)
10 car, 13 bus, 15 motorcycle, 16 on-rails,        8 vehicle
18 truck, 20 other-vehicle, 11 bicycle,
252, 256-259 moving vehicles
30 person, 254 moving-person                       17 person
31 bicyclist, 32 motorcyclist, 253, 255            0 void: a rider is neither a person's
                                                   shape nor a vehicle's; not learned
40 road, 44 parking, 60 lane-marking               10 asphalt
48 sidewalk, 49 other-ground                       23 concrete
50 building                                        12 building
51 fence                                           18 fence
52 other-structure                                 27 barrier
70 vegetation                                      4 tree (KITTI's vegetation is mostly
                                                   crowns and hedges; it has no bush class)
71 trunk                                           4 tree
72 terrain                                         3 grass
80 pole, 81 traffic-sign                           5 pole
99 other-object                                    9 object
=================================================  =====================================
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.errors import InvalidParameter

#: SemanticKITTI raw id -> name (the ids its label files can hold).
NAMES: dict[int, str] = {
    0: "unlabeled", 1: "outlier", 10: "car", 11: "bicycle", 13: "bus", 15: "motorcycle",
    16: "on-rails", 18: "truck", 20: "other-vehicle", 30: "person", 31: "bicyclist",
    32: "motorcyclist", 40: "road", 44: "parking", 48: "sidewalk", 49: "other-ground",
    50: "building", 51: "fence", 52: "other-structure", 60: "lane-marking", 70: "vegetation",
    71: "trunk", 72: "terrain", 80: "pole", 81: "traffic-sign", 99: "other-object",
    252: "moving-car", 253: "moving-bicyclist", 254: "moving-person",
    255: "moving-motorcyclist", 256: "moving-on-rails", 257: "moving-bus",
    258: "moving-truck", 259: "moving-other-vehicle",
}

#: SemanticKITTI raw id -> RELLIS-3D id (see the module docstring).
TO_RELLIS: dict[int, int] = {
    0: 0, 1: 0,
    10: 8, 11: 8, 13: 8, 15: 8, 16: 8, 18: 8, 20: 8,
    252: 8, 256: 8, 257: 8, 258: 8, 259: 8,
    30: 17, 254: 17,
    31: 0, 32: 0, 253: 0, 255: 0,
    40: 10, 44: 10, 60: 10,
    48: 23, 49: 23,
    50: 12, 51: 18, 52: 27,
    70: 4, 71: 4, 72: 3,
    80: 5, 81: 5, 99: 9,
}

#: The SPEC's ``--ontology semantickitti`` groups: ground-truth SemanticKITTI ids per group.
EVAL_GROUPS: dict[str, tuple[int, ...]] = {
    "terrain": (72,),
    "vegetation": (70, 71),
    "person": (30, 254),
}
#: RELLIS ids a prediction must have to count for each group (every other id: "other").
PREDICTION_GROUPS: dict[str, tuple[int, ...]] = {
    "terrain": (3,),
    "vegetation": (4, 19),
    "person": (17,),
}
#: Ground-truth ids that are not scored: unlabelled and outlier.
UNSCORED: tuple[int, ...] = (0, 1)


def unknown_ids(ids: npt.ArrayLike) -> list[int]:
    """The distinct ids in ``ids`` that SemanticKITTI does not define (sorted)."""
    u = np.unique(np.asarray(ids))
    return [int(i) for i in u if int(i) not in NAMES]


def to_rellis(ids: npt.ArrayLike) -> npt.NDArray[np.uint32]:
    """RELLIS-3D ids (N,) uint32 of SemanticKITTI semantic ids (N,).

    Raises InvalidParameter naming the ids when some are not SemanticKITTI ids (e.g. a RELLIS label
    file passed as SemanticKITTI): a silent 0 would hide the mistake.
    """
    a = np.asarray(ids)
    bad = unknown_ids(a)
    if bad:
        raise InvalidParameter(
            f"the labels hold ids {bad[:8]} that are not SemanticKITTI ids; is this label "
            "file in the RELLIS-3D ontology?"
        )
    lut = np.zeros(max(NAMES) + 1, dtype=np.uint32)
    for k, v in TO_RELLIS.items():
        lut[k] = v
    return lut[a.astype(np.int64)]
