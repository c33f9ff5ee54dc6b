"""The 13 traffic-element classes (OpenLane-V2 attribute ids)."""

from __future__ import annotations

from dataclasses import dataclass

LIGHT = "traffic_light"
SIGN = "road_sign"
KINDS = (LIGHT, SIGN)
# OpenLane-V2's ``category`` of a traffic element (its ``data/README.md``, "Annotations": 1 traffic_light,
# 2 road_sign) and the kind it names
KIND_OF_CATEGORY = {1: LIGHT, 2: SIGN}


@dataclass(frozen=True)
class TEClass:
    class_id: int
    name: str
    kind: str  # LIGHT or SIGN

    @property
    def category(self) -> int:
        """OpenLane-V2 ``category``: 1 traffic_light, 2 road_sign."""
        return 1 if self.kind == LIGHT else 2


TE_CLASSES: tuple[TEClass, ...] = (
    TEClass(0, "unknown", LIGHT),
    TEClass(1, "red", LIGHT),
    TEClass(2, "green", LIGHT),
    TEClass(3, "yellow", LIGHT),
    TEClass(4, "go_straight", SIGN),
    TEClass(5, "turn_left", SIGN),
    TEClass(6, "turn_right", SIGN),
    TEClass(7, "no_left_turn", SIGN),
    TEClass(8, "no_right_turn", SIGN),
    TEClass(9, "u_turn", SIGN),
    TEClass(10, "no_u_turn", SIGN),
    TEClass(11, "slight_left", SIGN),
    TEClass(12, "slight_right", SIGN),
)
NUM_CLASSES = len(TE_CLASSES)
_BY_NAME = {c.name: c for c in TE_CLASSES}


class UnknownClassError(ValueError):
    pass


def te_class(class_id: int) -> TEClass:
    if isinstance(class_id, bool) or not isinstance(class_id, int) or not 0 <= class_id < NUM_CLASSES:
        raise UnknownClassError(f"unknown traffic-element class id {class_id!r} (valid: 0..{NUM_CLASSES - 1})")
    return TE_CLASSES[class_id]


def te_class_by_name(name: str) -> TEClass:
    try:
        return _BY_NAME[name]
    except KeyError:
        raise UnknownClassError(f"unknown traffic-element class name {name!r} (valid: {sorted(_BY_NAME)})") from None
