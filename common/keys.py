"""Every Zenoh key expression of bjot, in one table, and who uses each.

`KEY_TABLE` is the contract: each row names a key (a pattern below `bjot/<mission>/`), the wire message
it carries, and which roles publish (put), subscribe, query (get) and declare (a queryable or a
liveliness token) on it. docs/wire.md's key table is checked against it (tests/test_keys.py).
`Keys(mission)` builds the concrete expressions the code uses; nothing else spells a key.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["KEY_TABLE", "KeySpec", "Keys"]


@dataclass(frozen=True)
class KeySpec:
    """One key expression of the contract and its users (role names; `every role` = scanner, ap, robot)."""

    name: str
    pattern: str
    """below `bjot/<mission>/`; `<rid>`, `<aid>`, `<ver>`, `<chunk>`, `<role>`, `<id>` are placeholders"""
    message: str
    """the wire type name carried (docs/wire.md §1), or `-` for none"""
    publishers: tuple[str, ...] = ()
    subscribers: tuple[str, ...] = ()
    queriers: tuple[str, ...] = ()
    declarers: tuple[str, ...] = ()
    """who declares a queryable (a `get` is answered here) or a liveliness token on it"""
    note: str = ""


EVERY_ROLE = ("scanner", "ap", "robot")

KEY_TABLE: tuple[KeySpec, ...] = (
    KeySpec("poi", "poi", "poi", publishers=("scanner",), subscribers=("ap",), queriers=("ap", "robot"),
            declarers=("scanner",), note="queryable: late joiners get the PoI message"),
    KeySpec("status", "robot/<rid>/status", "status", publishers=("robot",), subscribers=("ap", "launcher")),
    KeySpec("tasks", "robot/<rid>/tasks", "tasks", publishers=("ap",), subscribers=("robot", "launcher"),
            note="re-sent until the robot's status shows the allocation version"),
    KeySpec("event", "robot/<rid>/event", "event", publishers=("robot",), subscribers=("ap", "launcher")),
    KeySpec("knowledge", "robot/<rid>/knowledge", "knowledge", publishers=("robot",),
            subscribers=("ap", "robot", "launcher")),
    KeySpec("model_manifest", "robot/<rid>/model/<ver>/manifest", "model_manifest", publishers=("robot",),
            subscribers=("ap", "launcher"), queriers=("ap",), declarers=("robot",),
            note="a lost manifest is fetched by a get (no payload)"),
    KeySpec("model_chunk", "robot/<rid>/model/<ver>/<chunk>", "model_chunk", publishers=("robot",),
            subscribers=("ap", "launcher"), queriers=("ap",), declarers=("robot",),
            note="repair: a get on robot/<rid>/model/<ver>/* with a repair_request payload"),
    KeySpec("plan", "ap/<aid>/plan", "plan", publishers=("ap",), subscribers=("ap", "robot", "launcher"),
            note="the lead AP's plan (only the lead publishes, on its own <aid>), to the other APs and to the "
                 "robots, which take tasks only from the AP the plan names for them"),
    KeySpec("control", "ap/<aid>/control", "control", publishers=("ap",), subscribers=("launcher",),
            note="mission_complete and the phase from the lead AP, each AP on its own <aid> alone: the launcher takes "
                 "them only from the AP that leads when they come (a stop here is refused)"),
    KeySpec("stop", "stop", "control", publishers=("launcher",), subscribers=(*EVERY_ROLE, "launcher"),
            note="stop from the launcher or an operator only (a mission_complete here is refused)"),
    KeySpec("metrics", "metrics/<role>/<id>", "metrics", publishers=EVERY_ROLE, subscribers=("launcher",),
            note="re-sent until collected/<role>/<id> confirms it: a subscriber must keep one per (role, id)"),
    KeySpec("collected", "collected/<role>/<id>", "-", queriers=EVERY_ROLE, declarers=("launcher",),
            note="the launcher answers once it holds that process's metrics"),
    KeySpec("alive", "alive/<role>/<id>", "-", subscribers=("ap", "robot", "launcher"), declarers=EVERY_ROLE,
            note="liveliness tokens; the AP watches alive/*/* for lost robots and APs, a robot and the launcher "
                 "alive/ap/* for the lead; ids outside the mission are refused"),
)


class Keys:
    """The concrete key expressions of one mission (`bjot/<mission>/...`), as the table above defines them."""

    def __init__(self, mission: str) -> None:
        self.root = f"bjot/{mission}"

    def poi(self) -> str:
        return f"{self.root}/poi"

    def robot(self, rid: int | str, leaf: str) -> str:
        """`robot/<rid>/<leaf>`, leaf one of status, tasks, event, knowledge."""
        return f"{self.root}/robot/{rid}/{leaf}"

    def status(self, rid: int | str = "*") -> str:
        return self.robot(rid, "status")

    def tasks(self, rid: int | str = "*") -> str:
        return self.robot(rid, "tasks")

    def event(self, rid: int | str = "*") -> str:
        return self.robot(rid, "event")

    def knowledge(self, rid: int | str = "*") -> str:
        return self.robot(rid, "knowledge")

    def models(self, rid: int | str = "*") -> str:
        """Every model key of a robot (manifests and chunks of every version): subscribers, the repair queryable."""
        return f"{self.root}/robot/{rid}/model/**"

    def model_manifest(self, rid: int | str, version: int | str) -> str:
        return f"{self.root}/robot/{rid}/model/{version}/manifest"

    def model_chunk(self, rid: int | str, version: int | str, index: int | str) -> str:
        return f"{self.root}/robot/{rid}/model/{version}/{index}"

    def ap(self, aid: int | str, leaf: str) -> str:
        return f"{self.root}/ap/{aid}/{leaf}"

    def plan(self, aid: int | str = "*") -> str:
        return self.ap(aid, "plan")

    def metrics(self, role: str = "*", pid: int | str = "*") -> str:
        return f"{self.root}/metrics/{role}/{pid}"

    def all_metrics(self) -> str:
        """What the launcher subscribes to: every metrics key."""
        return f"{self.root}/metrics/**"

    def collected(self, role: str = "*", pid: int | str = "*") -> str:
        """The launcher answers a get here once it holds that process's final metrics."""
        return f"{self.root}/collected/{role}/{pid}"

    def alive(self, role: str = "*", pid: int | str = "*") -> str:
        return f"{self.root}/alive/{role}/{pid}"

    def everything(self) -> str:
        """Every key of the mission (access control rules scope a mission with it)."""
        return f"{self.root}/**"

    def control(self, aid: int | str) -> str:
        """AP `aid`'s own control key: its mission_complete and phase, to the launcher (`"*"`: every AP's, the
        launcher's subscription). One key per AP, so that the ACL lets AP a speak only for itself and the launcher
        can take the end of the mission from the lead alone (app/completion.py `LeadWatch`)."""
        return self.ap(aid, "control")

    def control_ap(self, key: str) -> int | None:
        """The AP id a concrete control key names (`bjot/<mission>/ap/<aid>/control`), or None for any other key
        (another mission's, another leaf, a wildcard, an id that is no number)."""
        head, sep, rest = key.partition(f"{self.root}/ap/")
        if head or not sep:
            return None
        aid, sep, leaf = rest.partition("/")
        if not sep or leaf != "control" or not (aid.isascii() and aid.isdigit()) or str(int(aid)) != aid:
            return None  # only the id as Keys spells it ("00" is no AP's key under the ACL)
        return int(aid)

    def stop(self) -> str:
        """stop, from the launcher (or an operator) to every role: a key of its own, so that the ACL can keep
        the power to stop a mission apart from the power to declare it complete."""
        return f"{self.root}/stop"
