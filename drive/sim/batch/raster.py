"""The batched core's image observation: highway-env's top-down grayscale view, rasterised into arrays.

What `GrayscaleObservation` shows of the straight road, drawn as pygame draws it through highway-env's
graphics: a grey ground, 1-pixel lane lines (continuous at the road's edges, 3 m stripes every 4.33 m
between lanes, placed from the window's origin as `LaneGraphics` places them), and each vehicle's sprite
in road order, centred on its pixel position. Positions follow `WorldSurface`: the window centres the
ego at `centering_position`, and world metres map to pixels by truncating `(x - origin) * scaling`.

Vehicle sprites are highway-env's own: each one is drawn once by `VehicleGraphics.display` on a black
and on a white canvas (the pixels that differ are background) and cached, keyed by the vehicle's class, its crashed flag and its rotation (and the
continuous ego's steering, which turns its drawn tyres), rotations to a hundredth of a degree: the one
approximation, a pixel now and then at a rotated sprite's edge. A sprite at a screen edge is shifted as
pygame's blit truncates its origin.
tools/bench/batch_images.py measures the per-pixel agreement with highway-env's frames.

The grey levels are highway-env's: numpy's dot of each colour with the RGB weights, clipped, truncated.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from drive.sim.batch.dynamics import LANE_LENGTH, LANE_WIDTH, jit

STRIPE_SPACING = 4.33  # LaneGraphics
STRIPE_LENGTH = 3.0
STRIPE_WIDTH = 0.3  # drawn max(pix(0.3), 1) wide: 1 pixel below scaling 6.67 (core.py refuses more)
VISIBLE_MARGIN_PX = 50  # WorldSurface.is_visible
GREY, WHITE = (100, 100, 100), (255, 255, 255)  # WorldSurface
# Rotated sprites are cached per hundredth of a degree: finer, and nearly every rotated vehicle of every
# frame would need pygame to draw a new one.
ANGLE_STEPS_PER_DEGREE = 100
_STRAIGHT_HEADING = 2 * np.pi / 180  # VehicleGraphics draws headings within 2 degrees unrotated
# Sprite kinds: (class, crashed). Class 0: the meta-action ego (MDPVehicle), 1: the continuous ego
# (Vehicle), 2: traffic (IDMVehicle).
MDP_EGO, CONTINUOUS_EGO, TRAFFIC = 0, 1, 2


def _grey_levels(colours: np.ndarray, weights: list[float], shape: tuple[int, int]) -> np.ndarray:
    """The grey level of each RGB colour, computed as GrayscaleObservation does on a full frame."""
    levels = np.empty(len(colours), dtype=np.uint8)
    for k, colour in enumerate(colours):
        frame = np.broadcast_to(np.asarray(colour, dtype=np.uint8), (*shape, 3)).copy()
        levels[k] = np.dot(frame[..., :3], weights).clip(0, 255).astype(np.uint8)[0, 0]
    return levels


class SpriteCache:
    """highway-env's vehicle sprites as grey-level and opacity arrays, drawn by pygame on first use."""

    def __init__(self, scaling: float, weights: list[float], shape: tuple[int, int]) -> None:
        os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame

        self._pygame = pygame
        self.scaling, self.weights, self.shape = scaling, weights, shape
        self._ids: dict[tuple[int, bool, int, int], int] = {}
        # Sprites are drawn centred on pixel (canvas // 2, canvas // 2) of a canvas that holds any rotation.
        self.canvas = 2 * (int(7.0 * scaling) + 2)
        self.size = 0  # sprites drawn; the arrays below have room for more, and double when full
        self.grey = np.zeros((16, self.canvas, self.canvas), dtype=np.uint8)
        self.opaque = np.zeros((16, self.canvas, self.canvas), dtype=np.bool_)
        self.bounds = np.zeros((16, 4), dtype=np.int64)  # the opaque pixels' box: u from, to, v from, to
        self.offsets = np.zeros((16, 2))  # blit origin minus the vehicle's pixel, before truncation
        self._levels: dict[tuple[int, int, int], int] = {}

    def sprite(self, kind: int, crashed: bool, heading: float, steering: float) -> int:
        """The id of the sprite of a vehicle of `kind` at `heading` (rad) and `steering` (rad)."""
        angle = (
            0 if abs(heading) <= _STRAIGHT_HEADING else round(math.degrees(-heading) * ANGLE_STEPS_PER_DEGREE)
        )
        turn = round(math.degrees(-steering) * ANGLE_STEPS_PER_DEGREE) if kind == CONTINUOUS_EGO else 0
        key = (kind, bool(crashed), angle, turn)
        found = self._ids.get(key)
        if found is None:
            found = self._ids[key] = self._draw(
                kind, bool(crashed), angle / ANGLE_STEPS_PER_DEGREE, turn / ANGLE_STEPS_PER_DEGREE
            )
        return found

    def _draw(self, kind: int, crashed: bool, angle_deg: float, turn_deg: float) -> int:
        from highway_env.road.graphics import WorldSurface
        from highway_env.vehicle.behavior import IDMVehicle
        from highway_env.vehicle.controller import MDPVehicle
        from highway_env.vehicle.graphics import VehicleGraphics
        from highway_env.vehicle.kinematics import Vehicle

        pygame = self._pygame
        layers = []
        for background in ((0, 0, 0), (255, 255, 255)):  # a pixel the sprite leaves alone keeps both
            canvas = WorldSurface((self.canvas, self.canvas), 0, pygame.Surface((self.canvas, self.canvas)))
            canvas.fill(background)
            canvas.scaling = self.scaling
            centre = (self.canvas // 2 + 0.5) / self.scaling  # world metres of the canvas's middle pixel
            position = [centre, centre]
            heading = -math.radians(angle_deg)
            cls = (MDPVehicle, Vehicle, IDMVehicle)[kind]
            vehicle = cls(None, position, heading, 0.0)
            vehicle.crashed = crashed
            vehicle.action = {"steering": -math.radians(turn_deg), "acceleration": 0.0}
            # VehicleGraphics rotates by the heading itself, so hand it one that rounds to this angle.
            vehicle.heading = heading if angle_deg else 0.0
            VehicleGraphics.display(vehicle, canvas, offscreen=True)
            layers.append(pygame.surfarray.array3d(canvas).astype(np.int64))
        black, white = layers
        opaque = np.all(black == white, axis=-1)
        grey = np.zeros((self.canvas, self.canvas), dtype=np.uint8)
        for colour in {tuple(c) for c in black[opaque].tolist()}:
            level = self._levels.get(colour)
            if level is None:
                level = self._levels[colour] = int(
                    _grey_levels(np.array([colour]), self.weights, self.shape)[0]
                )
            grey[np.all(black == colour, axis=-1) & opaque] = level
        if self.size == len(self.grey):
            for name in ("grey", "opaque", "bounds", "offsets"):
                array = getattr(self, name)
                setattr(self, name, np.concatenate([array, np.zeros_like(array)]))
        k = self.size
        self.grey[k], self.opaque[k], self.offsets[k] = grey, opaque, self._blit_offset(angle_deg)
        us, vs = np.nonzero(opaque)
        self.bounds[k] = [us.min(), us.max() + 1, vs.min(), vs.max() + 1] if len(us) else [0, 0, 0, 0]
        self.size += 1
        return k

    def _blit_offset(self, angle_deg: float) -> tuple[float, float]:
        """VehicleGraphics.blit_rotate's upper-left origin of the rotated sprite, less the vehicle's pixel:
        the same pygame vector arithmetic (pygame truncates the sum towards zero when it blits)."""
        vector = self._pygame.math.Vector2
        side = int(7.0 * self.scaling)  # the sprite's side: pix(LENGTH + 2 * tyre length)
        corners = [vector(p).rotate(angle_deg) for p in [(0, 0), (side, 0), (side, -side), (0, -side)]]
        low_x = min(corners, key=lambda p: p[0])[0]
        high_y = max(corners, key=lambda p: p[1])[1]
        pivot = vector(side / 2, -side / 2)
        moved = pivot.rotate(angle_deg) - pivot
        return (-side / 2 + low_x - moved[0], -side / 2 - high_y + moved[1])


@jit
def _line(frame: np.ndarray, x0: int, x1: int, y: int, level: int) -> None:
    """pygame.draw.line of width 1 between two pixels of one row (both ends included), clipped."""
    if y < 0 or y >= frame.shape[1]:
        return
    low, high = (x0, x1) if x0 <= x1 else (x1, x0)
    for x in range(max(low, 0), min(high, frame.shape[0] - 1) + 1):
        frame[x, y] = level


@jit
def _pix(length: float, scaling: float) -> int:
    return int(length * scaling)


@jit
def _stripe(
    frame: np.ndarray, start: float, end: float, origin_x: float, row: int, scaling: float, level: int
) -> None:
    """LaneGraphics.draw_stripes for one stripe from `start` to `end` m along the road, on pixel row `row`."""
    start, end = min(max(start, 0.0), LANE_LENGTH), min(max(end, 0.0), LANE_LENGTH)
    if abs(start - end) > 0.5 * STRIPE_LENGTH:
        _line(frame, _pix(start - origin_x, scaling), _pix(end - origin_x, scaling), row, level)


@jit
def draw_frames(
    active: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    count: np.ndarray,
    lanes: int,
    scaling: float,
    centering: np.ndarray,
    sprite_ids: np.ndarray,
    sprite_grey: np.ndarray,
    sprite_opaque: np.ndarray,
    sprite_bounds: np.ndarray,
    sprite_offsets: np.ndarray,
    ground: int,
    marking: int,
    out: np.ndarray,
) -> None:
    """Draw every active env's frame into `out` (envs, width, height): ground, lane lines, then the
    vehicles' sprites (`sprite_ids` (envs, vehicles), -1 for none) in road order."""
    width, height = out.shape[1], out.shape[2]
    half = sprite_grey.shape[1] // 2
    stripes = int(2 * (height + width) / (STRIPE_SPACING * scaling))
    for e in range(active.shape[0]):
        if not active[e]:
            continue
        frame = out[e]
        frame[:, :] = ground
        origin_x = x[e, 0] - centering[0] * width / scaling
        origin_y = y[e, 0] - centering[1] * height / scaling
        s0 = (int(origin_x) // STRIPE_SPACING - stripes // 2) * STRIPE_SPACING
        for k in range(lanes):
            for side in range(2):
                lateral = (side - 0.5) * LANE_WIDTH
                row = _pix(k * LANE_WIDTH + lateral - origin_y, scaling)
                edge = (side == 0 and k == 0) or (side == 1 and k == lanes - 1)
                if edge:  # a continuous line over the whole window
                    end = s0 + stripes * STRIPE_SPACING + STRIPE_LENGTH
                    _stripe(frame, s0 + 0 * STRIPE_SPACING, end, origin_x, row, scaling, marking)
                elif side == 0:  # stripes between lanes (the lane on the other side draws none)
                    for n in range(stripes):
                        start = s0 + n * STRIPE_SPACING
                        _stripe(frame, start, start + STRIPE_LENGTH, origin_x, row, scaling, marking)
        for i in range(count[e]):
            sprite = sprite_ids[e, i]
            if sprite < 0:
                continue
            px = _pix(x[e, i] - origin_x, scaling)
            py = _pix(y[e, i] - origin_y, scaling)
            # The canvas placed the sprite at floor(offset); a blit truncates a negative origin upwards.
            left, top = px + sprite_offsets[sprite, 0], py + sprite_offsets[sprite, 1]
            px += int(left) - math.floor(left)
            py += int(top) - math.floor(top)
            for u in range(sprite_bounds[sprite, 0], sprite_bounds[sprite, 1]):
                fx = px - half + u
                if fx < 0 or fx >= width:
                    continue
                for v in range(sprite_bounds[sprite, 2], sprite_bounds[sprite, 3]):
                    fy = py - half + v
                    if 0 <= fy < height and sprite_opaque[sprite, u, v]:
                        frame[fx, fy] = sprite_grey[sprite, u, v]


@jit
def straight_sprites(
    active: np.ndarray, x: np.ndarray, y: np.ndarray, heading: np.ndarray, crashed: np.ndarray, count: np.ndarray,
    scaling: float, centering: np.ndarray, width: int, height: int, table: np.ndarray, continuous: bool,
    out: np.ndarray,
) -> None:  # fmt: skip
    """out[e, i]: vehicle i's sprite where it is drawn unrotated (`table[kind, crashed]`), -2 where its
    sprite needs drawing by pygame (rotated, or the continuous ego's tyres), -1 where it is off screen
    (WorldSurface.is_visible, 50 px margin)."""
    for e in range(active.shape[0]):
        if not active[e]:
            continue
        origin_x = x[e, 0] - centering[0] * width / scaling
        origin_y = y[e, 0] - centering[1] * height / scaling
        for i in range(count[e]):
            px = _pix(x[e, i] - origin_x, scaling)
            py = _pix(y[e, i] - origin_y, scaling)
            margin = VISIBLE_MARGIN_PX
            if not (-margin < px < width + margin and -margin < py < height + margin):
                out[e, i] = -1
            elif abs(heading[e, i]) > _STRAIGHT_HEADING or (i == 0 and continuous):
                out[e, i] = -2
            else:
                kind = (CONTINUOUS_EGO if continuous else MDP_EGO) if i == 0 else TRAFFIC
                out[e, i] = table[kind, 1 if crashed[e, i] else 0]


class Rasteriser:
    """Grayscale frames of a BatchCore's envs, stacked as GrayscaleObservation stacks them."""

    def __init__(
        self, observation: dict[str, Any], centering: list[float], num_envs: int, lanes: int
    ) -> None:
        self.width, self.height = (int(v) for v in observation["observation_shape"])
        self.stack = int(observation["stack_size"])
        self.scaling = float(observation["scaling"])
        self.centering = np.asarray(observation.get("centering_position") or centering, dtype=float)
        self.weights = list(observation["weights"])
        self.lanes = lanes
        self.sprites = SpriteCache(self.scaling, self.weights, (self.width, self.height))
        self.ground, self.marking = _grey_levels(
            np.array([GREY, WHITE]), self.weights, (self.width, self.height)
        )
        self.frames = np.zeros((num_envs, self.stack, self.width, self.height), dtype=np.uint8)
        self._straight = np.array(
            [[self.sprites.sprite(kind, crashed, 0.0, 0.0) for crashed in (False, True)] for kind in range(3)]
        )

    def draw(self, core: Any, mask: np.ndarray, restart: np.ndarray) -> np.ndarray:
        """Add the current frame of each env of `mask` to its stack (cleared first where `restart`)."""
        n, vehicles = core.x.shape
        ids = np.full((n, vehicles), -1, dtype=np.int64)
        continuous = core.continuous
        straight_sprites(
            mask, core.x, core.y, core.heading, core.crashed, core.count, self.scaling, self.centering,
            self.width, self.height, self._straight, continuous, ids,
        )  # fmt: skip
        for e, i in zip(*np.nonzero(ids == -2), strict=True):
            kind = (CONTINUOUS_EGO if continuous else MDP_EGO) if i == 0 else TRAFFIC
            ids[e, i] = self.sprites.sprite(kind, core.crashed[e, i], core.heading[e, i], core.steering[e, i])
        latest = np.zeros((n, self.width, self.height), dtype=np.uint8)
        draw_frames(
            mask, core.x, core.y, core.count, self.lanes, self.scaling, self.centering, ids,
            self.sprites.grey, self.sprites.opaque, self.sprites.bounds, self.sprites.offsets, int(self.ground), int(self.marking), latest,
        )  # fmt: skip
        self.frames[restart] = 0
        if mask.all():
            self.frames[:, :-1] = self.frames[:, 1:]
            self.frames[:, -1] = latest
        else:
            self.frames[mask] = np.roll(self.frames[mask], -1, axis=1)
            self.frames[mask, -1] = latest[mask]
        return self.frames.copy()
