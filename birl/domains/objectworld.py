"""Object-World: the thesis variant (angle action) and Levine's canonical one.

>>> from birl.domains import objectworld
>>> world = objectworld.thesis(setting=2, seed=0)        # 5×5, 2 blue + 1 red, K = 16
>>> levine = objectworld.levine(n=16, determinism=0.7, seed=0)

Both grids index cells row-major from the bottom-left corner, ``s = y·n + x``
(``world.coords(s) -> (x, y)``, ``world.index(x, y) -> s``). Objects are a numpy structured
array with fields ``x``, ``y``, ``outer``, ``inner`` (:data:`OBJECT_DTYPE`; colours from 1,
``inner = 0`` for none). The thesis variant is in :mod:`birl.domains.objectworld_thesis`,
Levine's in :mod:`birl.domains.objectworld_levine`; this module gathers their public names.
"""

from birl.domains.objectworld_grid import (
    METRICS,
    OBJECT_DTYPE,
    cell_coords,
    make_objects,
    nearest_distance,
    solve_policy,
)
from birl.domains.objectworld_levine import (
    ACTIONS,
    MOVES,
    LevineConfig,
    LevineWorld,
    build_levine,
    levine,
    levine_features,
    levine_reward,
    levine_step,
)
from birl.domains.objectworld_thesis import (
    DIRECTIONS,
    SETTINGS,
    ThesisConfig,
    ThesisSetting,
    ThesisWorld,
    build_thesis,
    sector_bounds,
    sector_probabilities,
    simulate,
    thesis,
    thesis_reward,
)

__all__ = [
    "ACTIONS",
    "DIRECTIONS",
    "METRICS",
    "MOVES",
    "OBJECT_DTYPE",
    "SETTINGS",
    "LevineConfig",
    "LevineWorld",
    "ThesisConfig",
    "ThesisSetting",
    "ThesisWorld",
    "build_levine",
    "build_thesis",
    "cell_coords",
    "levine",
    "levine_features",
    "levine_reward",
    "levine_step",
    "make_objects",
    "nearest_distance",
    "sector_bounds",
    "sector_probabilities",
    "simulate",
    "solve_policy",
    "thesis",
    "thesis_reward",
]
