"""benchmarks/first_charges.py: the first plan's first charges, offline (no Zenoh)."""

import json

import pytest

from benchmarks import first_charges


def test_a_rule_must_be_a_known_first_plan_constant_with_a_positive_value():
    assert first_charges.parse_rule("SEED_GROUP_SLACK=1.2") == ("SEED_GROUP_SLACK", 1.2)
    for bad, what in (("HOP_SLACK=1", "NAME one of"), ("SEED_GROUP_SLACK", "NAME one of"),
                      ("SEED_GROUP_SLACK=x", "not a number"), ("SEED_GROUP_SLACK=0", "positive")):
        with pytest.raises(ValueError, match=what):
            first_charges.parse_rule(bad)
    assert first_charges.main(["--maps", "room-64-64-8", "--rule", "NOPE=1"]) == 2


@pytest.mark.slow  # two fleets, two first plans each, walked alone and blind: ~12 s
def test_separate_groups_for_blind_hops_give_a_city_crops_lone_station_its_first_robot(tmp_path, capsys):
    """Boston_0_256, its 128x128 crop at 128,0, seed 42 with robot 0 gone before the first plan: stations 2 and 3 are
    38 cells apart by estimate and 237 by path. With `SEED_GROUP_SLACK` the first plan sends robot 1 to station 2's
    group and the first charges cover all 14 victims of the optimum; with the hop slack as the group rule (1.2) robot
    1 goes for station 3, strands behind the block, and station 2's five victims are out of the first charges' reach."""
    out = tmp_path / "fc.json"
    assert first_charges.main(["--maps", "Boston_0_256@128:0:128:128", "--seeds", "42,",
                               "--rule", "SEED_GROUP_SLACK=1.2", "--json", str(out)]) == 0
    rows = {r["robot_0_killed"]: r for r in json.loads(out.read_text())["rows"]}
    killed = rows[True]
    assert killed["optimum"] == 14
    assert killed["code"]["covered"] == 14 and killed["code"]["stranded"] == 0
    assert killed["code"]["seeded"] == {"1": [1, 2]}
    assert killed["variant"]["covered"] == 9 and killed["variant"]["stranded"] == 1
    assert rows[False]["code"]["covered"] == rows[False]["optimum"]
    assert '"summary"' in capsys.readouterr().out
