"""World: generators, loading, PoI placement, sensor and energy rules."""

import numpy as np
import pytest

from common.errors import InfeasibleError, MapError
from common.world import (
    FULL_ENERGY,
    MAP_KINDS,
    MOVES,
    distance_field,
    generate_map,
    largest_free_component,
    load_map,
    place_pois,
    rescue_cost,
    save_map_png,
    sense,
)


@pytest.mark.parametrize("kind", MAP_KINDS)
def test_generators_are_seeded_and_pois_connected(kind):
    a, b = generate_map(kind, 48, 7), generate_map(kind, 48, 7)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, generate_map(kind, 48, 8))
    world = place_pois(a, 48, 6, 6, 7)
    comp = largest_free_component(a)
    for x, y in np.concatenate([world.victims, world.stations, world.robot_starts]):
        assert comp[y, x], f"PoI {(x, y)} outside the connected free component"
    cells = {tuple(p) for p in np.concatenate([world.victims, world.stations, world.robot_starts])}
    assert len(cells) == 60, "PoIs and robot starts must not share cells"
    # Every victim fits in one battery from its nearest station: out, worst rescue, back.
    field = distance_field(a, [tuple(s) for s in world.stations])
    for x, y in world.victims:
        assert 2 * field[y, x] + 20 < FULL_ENERGY


def test_sensor_bits_follow_move_order_and_map_edge():
    grid = np.zeros((4, 4), dtype=np.uint8)
    grid[0, 1] = 1  # the cell north of (1, 1)
    bits = sense(grid, (1, 1))
    assert bits.tolist() == [1, 0, 0, 0, 0, 0, 0, 0]
    corner = sense(grid, (0, 0))
    # N, NE, SW, W, NW are off the map; E is (1,0), an obstacle
    assert corner.tolist() == [1, 1, 1, 0, 0, 1, 1, 1]
    assert MOVES[2] == (1, 0)


def test_distance_field_uses_octile_costs():
    grid = np.zeros((5, 5), dtype=np.uint8)
    d = distance_field(grid, [(0, 0)])
    assert d[4, 4] == pytest.approx(4 * np.sqrt(2))
    assert d[0, 4] == pytest.approx(4)


def test_rescue_cost_is_seeded_and_in_range():
    costs = [rescue_cost(1, v) for v in range(200)]
    assert all(10 <= c <= 20 for c in costs)
    assert costs == [rescue_cost(1, v) for v in range(200)]
    assert costs != [rescue_cost(2, v) for v in range(200)]


def test_load_map_npy_png_and_errors(tmp_path):
    grid = generate_map("rubble", 16, 1)
    np.save(tmp_path / "m.npy", grid)
    assert np.array_equal(load_map(tmp_path / "m.npy"), grid)
    save_map_png(grid, tmp_path / "m.png")
    assert np.array_equal(load_map(tmp_path / "m.png"), grid)
    with pytest.raises(MapError, match="does not exist"):
        load_map(tmp_path / "missing.npy")
    (tmp_path / "bad.npy").write_bytes(b"not a numpy file")
    with pytest.raises(MapError, match="corrupt"):
        load_map(tmp_path / "bad.npy")
    np.save(tmp_path / "three.npy", np.full((8, 8), 3))
    with pytest.raises(MapError, match="0 \\(free\\) or 1"):
        load_map(tmp_path / "three.npy")
    np.save(tmp_path / "flat.npy", np.zeros(8))
    with pytest.raises(MapError, match="2-D"):
        load_map(tmp_path / "flat.npy")


def test_infeasible_placement_is_a_clear_error():
    grid = np.ones((8, 8), dtype=np.uint8)
    grid[0, :3] = 0
    with pytest.raises(InfeasibleError, match="largest free area"):
        place_pois(grid, 10, 1, 1, 0)
