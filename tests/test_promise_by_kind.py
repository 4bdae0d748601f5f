"""benchmarks/promise_by_kind.py: the by-kind table and the per-mission lines, a mission that ended in an error
included (it kept no promise, and the output says why)."""

import json

from benchmarks import promise_by_kind


def test_a_mission_that_ended_in_an_error_is_counted_and_named(tmp_path, capsys):
    ran = {"map": "maze-32-32-4", "map_kind": "maze", "condition": "default", "seed": 1, "ok": True,
           "victims_rescued": 16, "victims_total": 16, "victims_lost_by_fleet": 0, "robots_out_of_energy": 0,
           "robots_stranded": [], "victims_achievable_at_start": 16}
    failed = {"map": "den520d@200:200:96:96", "map_kind": "game", "condition": "default", "seed": 1,
              "error": "MapError: world.crop [200, 200, 96, 96] is not inside the 256x257 map"}
    matrix = tmp_path / "matrix.json"
    matrix.write_text(json.dumps({"rows": [ran, failed]}))
    assert promise_by_kind.main([str(matrix), "--rows"]) == 0
    out = capsys.readouterr().out
    assert "| **all** | 2 | 1 |" in out
    assert "1 of the missions ended in an error (counted as not kept)" in out and "not inside the 256x257" in out
    assert "den520d@200:200:96:96" in out and " ERROR MapError" in out
    assert "maze-32-32-4" in out and "16/16 optimum 16" in out
