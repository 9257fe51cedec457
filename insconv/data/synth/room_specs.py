"""The room types: which furniture each holds (catalog name patterns, counts, placement roles)
and the colour ranges of walls and floors."""

from __future__ import annotations

from dataclasses import dataclass

ROOM_TYPES: tuple[str, ...] = ("bedroom", "living_room", "office", "kitchen", "bathroom", "classroom")


@dataclass(frozen=True)
class Role:
    """A furniture rule: which catalog items, how many, and how they are placed.

    place: "wall" | "corner" | "free" | "front" | "beside" | "around" | "wallmount";
    anchor: role name for front / beside / around (one placement per anchor instance);
    size bounds are on the catalog item (metres); z0 overrides the catalog elevation.
    """

    name: str
    label: str
    names: str | None = None
    exclude: str | None = None
    count: tuple[int, int] = (1, 1)
    prob: float = 1.0
    place: str = "wall"
    anchor: str | None = None
    max_height: float | None = None
    min_height: float | None = None
    max_width: float | None = None
    min_width: float | None = None
    gap: tuple[float, float] = (0.01, 0.04)
    z0: tuple[float, float] | None = None
    centered: bool = False  # wall placement: prefer the middle of the wall


@dataclass(frozen=True)
class RoomSpec:
    """Size ranges (m), plan shape odds, openings and furniture roles of one room type."""

    width: tuple[float, float]
    depth: tuple[float, float]
    height: tuple[float, float]
    l_shape_prob: float
    windows: tuple[int, int]
    doors: tuple[int, int]
    roles: tuple[Role, ...]
    pictures: tuple[int, int] = (0, 2)
    curtain_prob: float = 0.5
    floor: str = "wood"  # wood | tiles | carpet
    double_door_prob: float = 0.0


_CHAIRS = "*chair|chair with cushion|class seat"
_NOT_DESK_CHAIR = "*armchair|baby high chair|bar chair|child chair|children chair|ryokan chair"
_DINING_TABLE = "table|*table|table with tablecloth|oak table|round table"

ROOM_SPECS: dict[str, RoomSpec] = {
    "bedroom": RoomSpec(
        width=(3.0, 4.8), depth=(3.0, 5.0), height=(2.45, 2.8), l_shape_prob=0.25,
        windows=(1, 2), doors=(1, 1), pictures=(1, 3), curtain_prob=0.7, floor="wood",
        roles=(
            Role("bed", "bed", exclude="crib|baby bed|bunk bed|mezzanine bed|hospital bed", place="wall",
                 centered=True),
            Role("nightstand", "cabinet", names="bedside table", count=(1, 2), prob=0.85,
                 place="beside", anchor="bed"),
            Role("wardrobe", "cabinet", names="wardrobe|cupboard|chest|dresser with drawers|drawers cabinet",
                 count=(1, 2), prob=0.9, place="wall"),
            Role("desk", "desk", prob=0.45, max_width=1.7),
            Role("desk_chair", "chair", names=_CHAIRS, exclude=_NOT_DESK_CHAIR, place="front",
                 anchor="desk", gap=(0.05, 0.25)),
            Role("bookshelf", "bookshelf", prob=0.4),
            Role("armchair", "chair", names="*armchair", prob=0.3, place="free"),
            Role("misc", "otherfurniture", names="radiator|puff|clothes rack|changing table", prob=0.3),
        ),
    ),
    "living_room": RoomSpec(
        width=(4.0, 7.0), depth=(3.6, 6.0), height=(2.5, 3.0), l_shape_prob=0.4,
        windows=(1, 3), doors=(1, 2), pictures=(1, 4), curtain_prob=0.8, floor="wood",
        double_door_prob=0.3,
        roles=(
            Role("sofa", "sofa", count=(1, 2), place="wall"),
            Role("coffee_table", "table", max_height=0.56, place="front", anchor="sofa",
                 gap=(0.35, 0.6), count=(1, 1)),
            Role("armchair", "chair", names="*armchair", count=(0, 2), prob=0.7, place="around",
                 anchor="coffee_table", gap=(0.3, 0.6)),
            Role("tv_cabinet", "cabinet", names="television cabinet|tv stand|dresser with drawers", prob=0.7),
            Role("bookshelf", "bookshelf", count=(1, 2), prob=0.7),
            Role("dining_table", "table", names=_DINING_TABLE, min_height=0.65, max_height=0.8,
                 max_width=2.0, prob=0.4, place="free"),
            Role("dining_chair", "chair", names=_CHAIRS, exclude=_NOT_DESK_CHAIR, count=(2, 4),
                 place="around", anchor="dining_table", gap=(0.02, 0.15)),
            Role("misc", "otherfurniture",
                 names="upright piano|grand piano|fireplace|radiator|puff|armchair ottoman|aquarium|bench",
                 count=(0, 2)),
        ),
    ),
    "office": RoomSpec(
        width=(3.0, 6.0), depth=(3.0, 5.5), height=(2.5, 3.0), l_shape_prob=0.25,
        windows=(1, 3), doors=(1, 1), pictures=(0, 3), curtain_prob=0.4, floor="carpet",
        roles=(
            Role("desk", "desk", count=(1, 3), max_width=2.0),
            Role("desk_chair", "chair", names=_CHAIRS, exclude=_NOT_DESK_CHAIR, place="front",
                 anchor="desk", gap=(0.05, 0.3)),
            Role("bookshelf", "bookshelf", count=(1, 2)),
            Role("cabinet", "cabinet", names="filing cabinet|drawers cabinet|chest|cupboard", count=(0, 2)),
            Role("meeting_table", "table", names=_DINING_TABLE + "|wooden*table|technical table",
                 min_height=0.65, max_height=0.85, prob=0.35, place="free"),
            Role("meeting_chair", "chair", names=_CHAIRS, exclude=_NOT_DESK_CHAIR, count=(2, 4),
                 place="around", anchor="meeting_table", gap=(0.02, 0.15)),
            Role("misc", "otherfurniture", names="dustbin|safe|water cooler|radiator|recycling bin",
                 count=(0, 2)),
        ),
    ),
    "kitchen": RoomSpec(
        width=(2.8, 4.8), depth=(2.8, 4.6), height=(2.4, 2.8), l_shape_prob=0.3,
        windows=(1, 2), doors=(1, 1), pictures=(0, 2), curtain_prob=0.4, floor="tiles",
        roles=(
            Role("kitchen_table", "table", names=_DINING_TABLE, min_height=0.65, max_height=0.8,
                 max_width=1.6, prob=0.6, place="free"),
            Role("kitchen_chair", "chair", names=_CHAIRS + "|stool", exclude=_NOT_DESK_CHAIR,
                 count=(2, 4), place="around", anchor="kitchen_table", gap=(0.02, 0.15)),
            Role("island", "counter", prob=0.25, place="free"),
            Role("misc", "otherfurniture", names="bullet trash can|radiator|washing machine", prob=0.4),
        ),
    ),
    "bathroom": RoomSpec(
        width=(2.0, 3.4), depth=(2.1, 3.6), height=(2.3, 2.7), l_shape_prob=0.15,
        windows=(0, 1), doors=(1, 1), pictures=(0, 1), curtain_prob=0.3, floor="tiles",
        roles=(
            Role("bathtub", "bathtub", prob=0.75, place="corner", max_width=1.9),
            Role("toilet", "toilet", names="toilets unit|bidet", place="wall"),
            Role("sink", "sink", names="washbasin|basin|small lavatory|vanity|double vanity",
                 count=(1, 2), place="wall"),
            Role("cabinet", "cabinet", names="drawers cabinet|chest|cupboard|small lower cabinet", prob=0.3),
            Role("misc", "otherfurniture", names="radiator|washing machine|clothes washing machine", prob=0.4),
        ),
    ),
    "classroom": RoomSpec(
        width=(6.0, 9.0), depth=(5.5, 8.0), height=(2.8, 3.3), l_shape_prob=0.1,
        windows=(2, 4), doors=(1, 2), pictures=(2, 5), curtain_prob=0.5, floor="tiles",
        roles=(
            Role("bookshelf", "bookshelf", count=(1, 3)),
            Role("cabinet", "cabinet", names="filing cabinet|drawers cabinet|cupboard|chest", count=(0, 2)),
            Role("misc", "otherfurniture", names="radiator|dustbin|recycling bin|locked locker", count=(0, 3)),
        ),
    ),
}

WALL_COLORS = [(0.10, 0.06, 0.93), (0.12, 0.12, 0.90), (0.58, 0.05, 0.90), (0.30, 0.08, 0.88),
                (0.08, 0.18, 0.92), (0.0, 0.0, 0.95), (0.55, 0.10, 0.82)]  # fmt: skip
FLOOR_COLORS = {
    "wood": [(0.08, 0.45, 0.62), (0.07, 0.55, 0.45), (0.09, 0.35, 0.75), (0.06, 0.5, 0.35)],
    "tiles": [(0.0, 0.0, 0.85), (0.08, 0.10, 0.75), (0.55, 0.08, 0.6), (0.1, 0.2, 0.55)],
    "carpet": [(0.6, 0.15, 0.45), (0.0, 0.0, 0.5), (0.05, 0.25, 0.5), (0.35, 0.2, 0.4)],
}
