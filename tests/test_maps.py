"""Map files people have (common/maps.py, world.load_map, world.crop/downsample, `bjot map`), on the public
Moving AI benchmark maps committed in benchmarks/maps/ and on broken files."""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from warm_cli import bjot

from app.cli import main
from common.config import load_config
from common.errors import ConfigError, MapError
from common.maps import (
    BENCHMARK_DIR,
    BENCHMARK_KINDS,
    benchmark_kind,
    benchmark_maps,
    downsample_grid,
    find_scen,
    free_areas,
    parse_movingai_map,
    parse_pgm,
    read_map,
    read_scen,
    scen_map_path,
)
from common.pathfinding import astar
from common.world import MAX_MAP_CELLS, build_world, largest_free_component, load_map

ROOT = Path(__file__).resolve().parents[1]
ROS = ROOT / "benchmarks" / "maps" / "ros"
MAP = "type octile\nheight 4\nwidth 5\nmap\n.....\n.@@T.\n.G.O.\nSW...\n"


def write(tmp_path: Path, name: str, text: str | bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return p


def one_line_map_error(path: Path, *needles: str) -> str:
    with pytest.raises(MapError) as e:
        load_map(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg, msg
    for needle in needles:
        assert needle in msg, msg
    return msg


# --------------------------------------------------------------------------- Moving AI .map


def test_movingai_symbols() -> None:
    grid = parse_movingai_map(MAP)
    assert grid.shape == (4, 5)
    expected = np.array([[0, 0, 0, 0, 0], [0, 1, 1, 1, 0], [0, 0, 0, 1, 0], [1, 1, 0, 0, 0]], dtype=np.uint8)
    assert np.array_equal(grid, expected)
    # CRLF line ends and a blank last line read the same
    assert np.array_equal(parse_movingai_map(MAP.replace("\n", "\r\n") + "\r\n"), expected)


@pytest.mark.parametrize("text, needles", [
    ("", ("empty file",)),
    ("type octile\nheight 4\n", ("truncated header", "width", "map")),
    ("type octile\nheight 4\nwidth 5\n", ("truncated header", "'map'")),
    ("type octile\nwidth 5\nmap\n.....\n", ("no 'height'",)),
    ("type hex\nheight 1\nwidth 1\nmap\n.\n", ("'hex'", "octile")),
    ("height 4\nwidth 5\nmap\n", ("line 1", "type octile")),
    ("type octile\nheight four\nwidth 5\nmap\n", ("'four'", "whole number")),
    ("type octile\nheight 0\nwidth 5\nmap\n", ("height 0",)),
    ("type octile\nheight 4\nwidth 5\nmap\n.....\n.....\n.....\n", ("height says 4 rows", "has 3")),
    ("type octile\nheight 2\nwidth 5\nmap\n.....\n.....\n.....\n", ("height says 2 rows", "has 3")),
    ("type octile\nheight 2\nwidth 5\nmap\n.....\n....\n", ("row 1", "4 cells", "width says 5")),
    ("type octile\nheight 2\nwidth 5\nmap\n.....\n..x..\n", ("row 1", "column 2", "unknown symbol 'x'")),
    ("type octile\nheight 999999\nwidth 999999\nmap\n", ("more than any map file",)),
])
def test_movingai_bad_files_one_line(tmp_path: Path, text: str, needles: tuple[str, ...]) -> None:
    one_line_map_error(write(tmp_path, "bad.map", text), *needles)


def test_binary_and_wrong_kind_of_file(tmp_path: Path) -> None:
    one_line_map_error(write(tmp_path, "img.map", b"\x89PNG\r\n\x1a\n\x00\x00"), "binary")
    one_line_map_error(write(tmp_path, "t.scen", "version 1\n"), "scenario", ".map it names")
    one_line_map_error(write(tmp_path, "m.txt", "hello"), "unsupported extension '.txt'")
    one_line_map_error(tmp_path, "folder")


def test_no_free_cell_is_said_before_placement(tmp_path: Path) -> None:
    walls = write(tmp_path, "walls.map", "type octile\nheight 5\nwidth 5\nmap\n" + "@@@@@\n" * 5)
    one_line_map_error(walls, "the map has no free cell")
    cfg = load_config(None, [f'world.map="{walls}"'])
    with pytest.raises(MapError, match="the map has no free cell"):
        build_world(cfg)


def test_every_committed_benchmark_map_reads() -> None:
    maps = benchmark_maps()
    kinds = [k for _, k, _ in maps]
    for kind in BENCHMARK_KINDS:
        assert kinds.count(kind) >= 2, (kind, kinds)
    for name, _kind, path in maps:
        grid = read_map(path).grid
        assert grid.dtype == np.uint8 and set(np.unique(grid)) <= {0, 1}
        assert (grid == 0).any(), name
        text = path.read_text().splitlines()
        assert (int(text[1].split()[1]), int(text[2].split()[1])) == grid.shape, name
    assert (BENCHMARK_DIR / "README.md").exists()


@pytest.mark.parametrize("name, kind", [
    ("maze-32-32-2", "maze"), ("maze512-1-0.map", "maze"), ("room-64-64-8", "room"),
    ("warehouse-10-20-10-2-1.map", "warehouse"), ("random-32-32-20", "random"), ("empty-48-48", "empty"),
    ("Berlin_1_256.map", "city"), ("Paris_1_256", "city"), ("den312d", "game"), ("lak303d.map", "game"),
    ("brc202d", "game"), ("ost003d", "game"), ("ht_chantry", "game"), ("ht_mansion_n", "game"),
    ("lt_gallowstemplar_n.map", "game"), ("maze-128-128-1", "maze"), ("AR0011SR.map", "game"),
    ("8room_000.map", "room"), ("64room_009", "room"), ("Aftershock.map", "other"), ("my_floor_plan.png", "other"),
])
def test_benchmark_kind(name: str, kind: str) -> None:
    assert benchmark_kind(name) == kind


# --------------------------------------------------------------------------- .scen and the move rule


def _scen_pairs() -> list[tuple[Path, Path]]:
    return [(p, scen_map_path(p, read_scen(p))) for p in sorted(BENCHMARK_DIR.glob("*.scen"))]


def test_scen_files_match_their_maps() -> None:
    pairs = _scen_pairs()
    assert len(pairs) >= 2
    for scen, map_path in pairs:
        assert find_scen(map_path) == scen
        tasks = read_scen(scen, read_map(map_path).grid)  # sizes match, every start and goal free
        assert len(tasks) > 100


def test_astar_equals_the_benchmark_optimal_lengths() -> None:
    """bjot's A* without corner cutting reproduces the .scen optimal lengths (octile, sqrt 2 diagonals) to the
    file's 8 decimals, on three benchmark maps; with corner cutting some tasks come out shorter."""
    checked = 0
    for scen, map_path in _scen_pairs():
        grid = read_map(map_path).grid
        tasks = read_scen(scen, grid)
        if grid.size > 32 * 32:
            tasks = tasks[::8]  # ost003d (194x194): every 8th task keeps the test fast
        shorter = 0
        for t in tasks:
            length = astar(grid, t.start, t.goal, corner_cutting=False).length
            assert abs(length - t.optimal) <= 1e-6, (map_path.name, t, length)
            cut = astar(grid, t.start, t.goal, corner_cutting=True).length
            assert cut <= length + 1e-9
            shorter += cut < length - 1e-6
            checked += 1
        assert shorter > 0, map_path.name  # the rule matters on every one of these maps
    assert checked > 500


def test_fig5b_tasks_from_scen_keep_the_benchmark_lengths() -> None:
    from experiments.ccq import make_tasks, scen_check, user_maps

    scens = [p for p, _ in _scen_pairs()]
    names, grids, tasks_by_map = user_maps(scens)
    assert names == [m.name for _, m in _scen_pairs()]
    tasks = make_tasks(names, grids, 25, seed=0, scens=tasks_by_map)
    assert tasks.scen_optimal is not None and not np.isnan(tasks.scen_optimal).any()
    assert len(tasks.optimal) == 25 * len(scens) and tasks.optimal.max() <= 40.0
    check = scen_check(tasks.optimal, tasks.scen_optimal)
    assert check["equal"] and check["differ"] == 0 and check["tasks"] == len(tasks.optimal), check
    # a .map with its .scen beside it takes the same tasks
    names2, _, scen2 = user_maps([m for _, m in _scen_pairs()])
    assert names2 == names and [len(s or []) for s in scen2] == [len(s or []) for s in tasks_by_map]


@pytest.mark.parametrize("text, needles", [
    ("0\tm.map\t4\t4\t0\t0\t1\t1\t1.4\n", ("line 1", "version 1")),
    ("version 1\n0\tm.map\t4\t4\t0\t0\t1\t1\n", ("line 2", "8 fields", "expected 9")),
    ("version 1\n0\tm.map\t4\t4\t0\t0\t1\tone\t1.4\n", ("line 2", "not a number")),
    ("version 1\n0\tm.map\t4\t4\t9\t0\t1\t1\t1.4\n", ("start x 9", "4x4")),
    ("version 1\n", ("no tasks",)),
    ("version 0\n", ("no optimal lengths",)),
])
def test_bad_scen_files(tmp_path: Path, text: str, needles: tuple[str, ...]) -> None:
    p = write(tmp_path, "m.scen", text)
    with pytest.raises(MapError) as e:
        read_scen(p)
    for needle in needles:
        assert needle in str(e.value) and str(p) in str(e.value), str(e.value)


def test_scen_for_another_map(tmp_path: Path) -> None:
    grid = read_map(BENCHMARK_DIR / "maze-32-32-2.map").grid
    with pytest.raises(MapError, match="obstacle on the map: wrong map"):
        read_scen(BENCHMARK_DIR / "random-32-32-20-random-1.scen", grid)
    with pytest.raises(MapError, match="is for a 32x32 map, the map is 5x4"):
        read_scen(BENCHMARK_DIR / "random-32-32-20-random-1.scen", parse_movingai_map(MAP))
    lonely = write(tmp_path, "x.scen", "version 1\n0\tnowhere.map\t4\t4\t0\t0\t1\t1\t1.41421356\n")
    with pytest.raises(MapError, match="'nowhere.map', is not beside it"):
        scen_map_path(lonely, read_scen(lonely))


# --------------------------------------------------------------------------- ROS map_server


def test_committed_ros_maps_equal_their_moving_ai_maps() -> None:
    den = read_map(ROS / "den312d.yaml")  # P5, unknown = the map's out-of-bounds cells
    assert np.array_equal(den.grid, read_map(BENCHMARK_DIR / "den312d.map").grid)
    assert den.unknown_cells > 0 and any("unknown cells" in n and "obstacles" in n for n in den.notes)
    assert den.ros is not None and den.ros.resolution == 0.05
    room = read_map(ROS / "room-32-32-4.yaml")  # P2, negate: 1
    assert np.array_equal(room.grid, read_map(BENCHMARK_DIR / "room-32-32-4.map").grid)
    assert room.unknown_cells == 0 and room.ros is not None and room.ros.negate


def _ros(tmp_path: Path, pixels: np.ndarray, yaml: str, maxval: int = 255) -> Path:
    h, w = pixels.shape
    body = pixels.astype(">u2" if maxval > 255 else np.uint8).tobytes()
    write(tmp_path, "m.pgm", f"P5\n# a comment\n{w} {h}\n{maxval}\n".encode() + body)
    return write(tmp_path, "m.yaml", "image: m.pgm\n" + yaml)


ROS_OK = "resolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"


def test_ros_thresholds_unknown_and_16_bit(tmp_path: Path) -> None:
    pixels = np.array([[254, 254, 205, 0], [254, 0, 254, 254], [254] * 4, [254] * 4])
    loaded = read_map(_ros(tmp_path, pixels, ROS_OK))
    assert loaded.grid.tolist() == [[0, 0, 1, 1], [0, 1, 0, 0], [0] * 4, [0] * 4]
    assert loaded.unknown_cells == 1 and "1 unknown cells" in loaded.notes[0]
    wide = read_map(_ros(tmp_path, pixels * 257, ROS_OK, maxval=65535))
    assert np.array_equal(wide.grid, loaded.grid)
    # a bare PGM reads with map_server's defaults and says so
    bare = read_map(tmp_path / "m.pgm")
    assert np.array_equal(bare.grid, wide.grid) and "defaults" in bare.notes[0]


@pytest.mark.parametrize("yaml, needles", [
    (ROS_OK.replace("0.05", "0"), ("resolution 0.0 must be > 0",)),
    (ROS_OK.replace("0.05", "-1"), ("resolution -1.0 must be > 0",)),
    (ROS_OK.replace("negate: 0", "negate: 2"), ("negate 2 must be 0 or 1",)),
    (ROS_OK.replace("0.196", "0.7"), ("free_thresh 0.7", "occupied_thresh")),
    (ROS_OK.replace("0.65", "1.5"), ("occupied_thresh 1.5",)),
    (ROS_OK.replace("origin: [0, 0, 0]", "origin: [0, 0]"), ("origin", "[x, y, yaw]")),
    (ROS_OK.replace("resolution: 0.05\n", ""), ("no 'resolution'",)),
    (ROS_OK + "mode: fancy\n", ("mode 'fancy'",)),
    (ROS_OK + "colour: red\n", ("unknown key 'colour'",)),
    (ROS_OK + "origin: [\n", ("not valid YAML",)),
])
def test_ros_bad_yaml(tmp_path: Path, yaml: str, needles: tuple[str, ...]) -> None:
    one_line_map_error(_ros(tmp_path, np.full((4, 4), 254), yaml), *needles)


def test_ros_inverted_image_and_missing_image(tmp_path: Path) -> None:
    # a map drawn the wrong way round: free space black, walls white, read with negate 0
    inverted = np.zeros((20, 20), dtype=np.uint8)
    inverted[0, :] = 254
    one_line_map_error(_ros(tmp_path, inverted, ROS_OK), "looks inverted", "negate: 1")
    one_line_map_error(_ros(tmp_path, np.zeros((8, 8)), ROS_OK), "the map has no free cell", "negate: 1")
    # the same image with negate: 1 is a fine map
    assert read_map(_ros(tmp_path, inverted, ROS_OK.replace("negate: 0", "negate: 1"))).grid.mean() < 0.1
    missing = write(tmp_path, "gone.yaml", "image: gone.pgm\n" + ROS_OK)
    one_line_map_error(missing, "image 'gone.pgm' does not exist")


@pytest.mark.parametrize("data, needle", [
    (b"P6\n4 4\n255\n", "not a PGM"),
    (b"P5\n4 4\n", "truncated PGM header"),
    (b"P5\n4 4\n255\n" + bytes(10), "10 bytes of pixels"),
    (b"P2\n2 2\n15\n1 2 3\n", "3 pixels"),
    (b"P2\n2 2\n15\n1 2 3 99\n", "exceeds the PGM maxval"),
    (b"P5\nfour 4\n255\n", "not a number"),
    (b"P5\n4 4\n70000\n", "maxval 70000"),
])
def test_bad_pgm(data: bytes, needle: str) -> None:
    with pytest.raises(MapError, match=needle):
        parse_pgm(data, "x.pgm")


def test_p2_with_comments() -> None:
    pixels, maxval = parse_pgm(b"P2\n# made by hand\n3 2\n# max\n9\n0 1 2\n# row two\n3 4 9\n")
    assert maxval == 9 and pixels.tolist() == [[0, 1, 2], [3, 4, 9]]


# --------------------------------------------------------------------------- PNG and .npy


def test_png_transparent_free_cells_are_free(tmp_path: Path) -> None:
    """A PNG whose free cells are transparent (RGBA 0,0,0,0) and whose walls are opaque black: the free cells
    must read as free, not as black obstacles (issue 21)."""
    rgba = np.zeros((8, 8, 4), dtype=np.uint8)
    rgba[2, :, 3] = 255  # one opaque black wall row; everything else fully transparent black
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "alpha.png")
    loaded = read_map(tmp_path / "alpha.png")
    expected = np.zeros((8, 8), dtype=np.uint8)
    expected[2] = 1
    assert np.array_equal(loaded.grid, expected) and "transparent" in loaded.notes[0]
    Image.fromarray(np.where(expected, 0, 255).astype(np.uint8), mode="L").save(tmp_path / "plain.png")
    assert np.array_equal(read_map(tmp_path / "plain.png").grid, expected)


# --------------------------------------------------------------------------- crop, downsample, size limits


def test_downsample_blocks_a_cell_if_any_fine_cell_is() -> None:
    fine = np.zeros((5, 7), dtype=np.uint8)
    fine[0, 0] = 1  # block (0, 0)
    fine[4, 6] = 1  # the cut-short corner block (2, 3)
    coarse = downsample_grid(fine, 2)
    assert coarse.shape == (3, 4)
    assert coarse.tolist() == [[1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]]
    rng = np.random.default_rng(3)
    for _ in range(30):
        g = (rng.random((int(rng.integers(4, 40)), int(rng.integers(4, 40)))) < 0.2).astype(np.uint8)
        f = int(rng.integers(1, 6))
        c = downsample_grid(g, f)
        for y, x in np.argwhere(c == 0):  # a free coarse cell: every fine cell in its block is free
            assert not g[y * f : (y + 1) * f, x * f : (x + 1) * f].any()


def test_crop_and_downsample_in_build_world() -> None:
    berlin = BENCHMARK_DIR / "Berlin_1_256.map"
    full = read_map(berlin).grid
    cfg = load_config(None, [f'world.map="{berlin}"', "world.crop=[64, 32, 96, 80]", "world.downsample=2",
                             "victims=8", "robots=2"])
    world = build_world(cfg)
    assert world.grid.shape == (40, 48)
    assert np.array_equal(world.grid, downsample_grid(full[32:112, 64:160], 2))
    for x, y in np.concatenate([world.victims, world.stations, world.robot_starts]):
        assert world.grid[y, x] == 0
    with pytest.raises(MapError, match=r"world.crop \[200, 0, 96, 80\].*not inside the 256x256 map"):
        load_map(berlin, crop=[200, 0, 96, 80])
    with pytest.raises(ConfigError, match="crop"):
        load_config(None, ["world.crop=[0, 0, 2, 2]"])
    with pytest.raises(ConfigError, match="downsample"):
        load_config(None, ["world.downsample=0"])


def test_over_large_maps_name_crop_and_downsample(tmp_path: Path) -> None:
    np.save(tmp_path / "wide.npy", np.zeros((4, 5000), dtype=np.uint8))
    msg = one_line_map_error(tmp_path / "wide.npy", "5000x4", "larger than 4096")
    assert "world.crop" in msg and "world.downsample" in msg
    side = int(MAX_MAP_CELLS**0.5) + 1
    np.save(tmp_path / "big.npy", np.zeros((side, side), dtype=np.uint8))
    msg = one_line_map_error(tmp_path / "big.npy", "cells", "world.crop", "world.downsample")
    assert load_map(tmp_path / "big.npy", downsample=2).shape == (-(-side // 2),) * 2  # shrunk, it runs


# --------------------------------------------------------------------------- free areas


def _bfs_sizes(grid: np.ndarray, corner_cutting: bool) -> list[int]:
    h, w = grid.shape
    seen = np.zeros((h, w), dtype=bool)
    sizes = []
    for y0, x0 in np.argwhere(grid == 0):
        if seen[y0, x0]:
            continue
        seen[y0, x0] = True
        queue, n = deque([(x0, y0)]), 0
        while queue:
            x, y = queue.popleft()
            n += 1
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    nx, ny = x + dx, y + dy
                    if (dx or dy) and 0 <= nx < w and 0 <= ny < h and not grid[ny, nx] and not seen[ny, nx]:
                        # the move rule: a diagonal needs both orthogonal cells free unless corners may be cut
                        if dx and dy and not corner_cutting and (grid[y, nx] or grid[ny, x]):
                            continue
                        seen[ny, nx] = True
                        queue.append((nx, ny))
        sizes.append(n)
    return sorted(sizes, reverse=True)


def test_free_areas_follow_the_move_rule() -> None:
    diagonal = np.array([[0, 1, 1, 1], [1, 0, 1, 1], [1, 1, 1, 1], [1, 1, 1, 0]], dtype=np.uint8)
    assert free_areas(diagonal)[1].tolist() == [1, 1, 1]  # no squeezing between two obstacles
    assert free_areas(diagonal, corner_cutting=True)[1].tolist() == [2, 1]
    rng = np.random.default_rng(5)
    for _ in range(60):
        g = (rng.random((int(rng.integers(4, 24)), int(rng.integers(4, 24)))) < rng.uniform(0.1, 0.6)).astype(
            np.uint8)
        for cc in (False, True):
            labels, sizes = free_areas(g, corner_cutting=cc)
            assert sizes.tolist() == _bfs_sizes(g, cc)
            assert ((labels >= 0) == (g == 0)).all()
            if len(sizes) and (len(sizes) == 1 or sizes[0] > sizes[1]):
                assert np.array_equal(labels == 0, largest_free_component(g, corner_cutting=cc))


# --------------------------------------------------------------------------- bjot map


def test_bjot_map_on_a_benchmark_map(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "paris.png"
    rc = main(["--log-level", "WARNING", "map", str(BENCHMARK_DIR / "Paris_1_256.map"), "--victims", "12",
               "--robots", "3", "--stations", "3", "--png", str(png)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "size:         256x256 = 65536 cells" in out
    grid = read_map(BENCHMARK_DIR / "Paris_1_256.map").grid
    assert f"free cells:   {int((grid == 0).sum())} " in out
    sizes = free_areas(grid)[1]
    assert f"free areas:   {len(sizes)}; the largest has {sizes[0]} cells" in out
    assert out.count("(") >= 12 + 3 + 3 and "stations:" in out and "robot starts:" in out
    with Image.open(png) as img:
        assert img.size[0] > 400


def test_bjot_map_crop_downsample_and_placement_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["map", str(BENCHMARK_DIR / "den520d.map"), "--set", "world.crop=[0, 0, 128, 128]",
               "--set", "world.downsample=4", "--victims", "500"])
    captured = capsys.readouterr()
    assert rc == 2
    assert "crop:         x 0, y 0, width 128, height 128" in captured.out
    assert "size:         32x32 = 1024 cells" in captured.out
    assert "placement:    cannot place them" in captured.out
    errors = [ln for ln in captured.err.splitlines() if "error" in ln]
    assert len(errors) == 1 and errors[0].startswith("bjot map: error:"), captured.err


def test_bjot_map_bad_files_exit_2_with_one_line(tmp_path: Path) -> None:
    bad = write(tmp_path, "bad.map", "type octile\nheight 3\nwidth 3\nmap\n...\n.?.\n...\n")
    walls = write(tmp_path, "walls.map", "type octile\nheight 4\nwidth 4\nmap\n" + "TTTT\n" * 4)
    for path, needle in ((bad, "unknown symbol '?'"), (walls, "the map has no free cell"),
                         (tmp_path / "none.map", "does not exist")):
        out = bjot("map", str(path), timeout=120, cwd=ROOT)  # a process of its own (tests/warm_cli.py)
        assert out.returncode == 2, out.stderr
        assert "Traceback" not in out.stderr
        lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and needle in lines[0] and str(path) in lines[0], out.stderr


def test_bjot_map_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["map", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--png" in out and "FILE" in out
