"""Mission config: TOML, --set overrides, validation errors that name the field."""

import pytest

from common.config import load_config
from common.errors import ConfigError


def test_defaults_and_overrides(tmp_path):
    cfg = load_config(overrides=["links.wireless.loss.p=0.2", "model.codec=fp16", "robots=4",
                                 "links.wireless.bandwidth_kbps=100"])
    assert cfg.links["wireless"].loss.model == "bernoulli"
    assert cfg.links["wireless"].loss.p == 0.2
    assert cfg.model.codec == "fp16" and cfg.robots == 4 and cfg.n_stations == 4
    assert cfg.link_for("ap", "robot") == "wireless" and cfg.link_for("scanner", "ap") == "cable"


def test_toml_file_keeps_default_links(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text('seed = 5\n[links.wireless]\nlatency_ms = 200\n[links.wireless.loss]\nmodel = "gilbert_elliott"\n'
                 'p_good_to_bad = 0.05\np_bad_to_good = 0.5\n')
    cfg = load_config(p)
    assert cfg.seed == 5 and cfg.links["wireless"].latency_ms == 200
    assert "cable" in cfg.links and cfg.links["wireless"].loss.model == "gilbert_elliott"


@pytest.mark.parametrize("override, field", [
    ("links.wireless.bandwidth_kbps=-1", "links.wireless.bandwidth_kbps"),
    ("links.wireless.loss.p=1.5", "links.wireless.loss.p"),
    ("nonsense=1", "nonsense"),
    ("world.kind=mars", "world.kind"),
    ("robots=0", "robots"),
    ("link_assignment.ap->robot=nowhere", "link_assignment"),
])
def test_invalid_values_name_the_field(override, field):
    with pytest.raises(ConfigError, match=field.split(".")[0]):
        load_config(overrides=[override])


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("this is = = not toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(tmp_path / "bad.toml")
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        load_config(overrides=["novalue"])


def test_example_mission_loads():
    from pathlib import Path

    cfg = load_config(Path(__file__).resolve().parents[1] / "examples" / "mission.toml")
    assert cfg.links["wireless"].loss.model == "gilbert_elliott" and cfg.robot.pathfinder == "ccq-memory"


def test_allocation_budgets_are_steps_and_become_allocator_options():
    from edge.allocation import allocator_options, make_allocator

    cfg = load_config(overrides=["allocation.pretrain_steps=5000", "allocation.further_steps=700",
                                 "allocation.pretrain_seconds=9", "seed=4"])
    opts = allocator_options(cfg.allocation, cfg.seed)
    assert opts == {"seed": 4, "pretrain_steps": 5000, "fine_tune_steps": 700, "train_seconds": 9.0}
    al = make_allocator(cfg.allocation.algorithm, **opts)
    assert (al.pretrain_steps, al.fine_tune_steps, al.train_seconds, al.seed) == (5000, 700, 9.0, 4)
    assert al.pretrain_config().total_steps == 5000
    # The defaults: the paper's 120k-decision schedule (~30 s on the idle dev machine) under a 120 s cap.
    d = load_config().allocation
    assert (d.pretrain_steps, d.pretrain_seconds, d.further_steps) == (120_000, 120.0, 30_000)
    greedy = load_config(overrides=["allocation.algorithm=greedy"])
    assert allocator_options(greedy.allocation, 1) == {}
    with pytest.raises(ConfigError):
        load_config(overrides=["allocation.pretrain_steps=0"])
