"""Key expressions of the wakeline keyspace (the Rust ``wakeline_schema::keys``): builders,
validation and parsing. Robots, services, nodes and model names are ``[a-z0-9_-]{1,64}``."""

from __future__ import annotations

import re

ROOT = "wakeline"
_NAME = re.compile(r"[a-z0-9_-]{1,64}")
#: Second segments of the keyspace that belong to services, never robots (Rust's
#: ``RESERVED_ROBOT_IDS``): ``wakeline/models/estimate`` is model ``estimate``'s record.
RESERVED_ROBOT_IDS = ("storage", "models", "formation", "pool", "farm")
#: Every robot's pressure samples / estimates.
ALL_PRESSURE = "wakeline/*/all/pressure"
ALL_ESTIMATES = "wakeline/*/estimate"
#: Everything of one robot / of every robot.
EVERYTHING = "wakeline/**"


class KeyError_(ValueError):
    """An invalid name or a key that is not a wakeline robot key (Rust's ``KeyError``)."""


def validate_name(what: str, value: str) -> str:
    if not isinstance(value, str) or not _NAME.fullmatch(value):
        raise KeyError_(f"invalid {what} {value!r}: use 1-64 characters of [a-z0-9_-]")
    return value


def validate_robot(r: str) -> str:
    """A robot id: a name, and not one of the services' segments."""
    validate_name("robot id", r)
    if r in RESERVED_ROBOT_IDS:
        raise KeyError_(f"robot id {r!r} is reserved: wakeline/{r}/... belongs to a service")
    return r


def robot(r: str) -> str:
    """``wakeline/<robot>/**``: everything a robot's services publish."""
    return f"{ROOT}/{validate_robot(r)}/**"


def pressure(r: str) -> str:
    return f"{ROOT}/{validate_robot(r)}/all/pressure"


def range_(r: str) -> str:
    return f"{ROOT}/{validate_robot(r)}/all/range"


def trial(r: str) -> str:
    return f"{ROOT}/{validate_robot(r)}/trial"


def estimate(r: str) -> str:
    return f"{ROOT}/{validate_robot(r)}/estimate"


def cmd_lateral(r: str) -> str:
    """Lateral commands for one robot (``LateralCommand``)."""
    return f"{ROOT}/{validate_robot(r)}/cmd/lateral"


def formation_spec(name: str) -> str:
    return f"{ROOT}/formation/{validate_name('formation name', name)}/spec"


def formation_state(name: str) -> str:
    """A formation's state (``FormationState``): links' health, robots' places in the column."""
    return f"{ROOT}/formation/{validate_name('formation name', name)}/state"


def status(r: str, service: str) -> str:
    return f"{ROOT}/{validate_robot(r)}/status/{validate_name('service', service)}"


def alive(r: str, service: str) -> str:
    return f"{ROOT}/{validate_robot(r)}/alive/{validate_name('service', service)}"


def storage_index(node: str = "*", robot_id: str | None = None) -> str:
    """The selector of a storage node's trial index (``*``: every node answers)."""
    if node != "*":
        validate_name("storage node", node)
    sel = f"{ROOT}/storage/{node}/trials/index"
    if robot_id is not None:
        sel += f"?robot={validate_robot(robot_id)}"
    return sel


def storage_trial(robot_id: str, trial_id: str, node: str = "*") -> str:
    """The key of one trial's MCAP file on a storage node (``*``: whichever node has it)."""
    if node != "*":
        validate_name("storage node", node)
    validate_robot(robot_id)
    if not trial_id or "/" in trial_id or "*" in trial_id or "$" in trial_id or "?" in trial_id:
        raise KeyError_(f"invalid trial id {trial_id!r}")
    return f"{ROOT}/storage/{node}/trials/{robot_id}/{trial_id}"


def storage_status(node: str) -> str:
    return f"{ROOT}/storage/{validate_name('storage node', node)}/status"


def model(name: str) -> str:
    return f"{ROOT}/models/{validate_name('model name', name)}"


def parse_robot_key(key: str) -> tuple[str, str, str | None]:
    """``wakeline/<robot>/<topic>`` -> (robot, topic, service): topic is ``pressure``, ``range``,
    ``trial``, ``estimate``, ``cmd_lateral``, ``status`` or ``alive`` (the last two with their
    service)."""
    parts = key.split("/")
    bad = KeyError_(f"key {key!r} is not a wakeline robot key")
    if len(parts) < 3 or parts[0] != ROOT or not _NAME.fullmatch(parts[1]):
        raise bad
    if parts[1] in RESERVED_ROBOT_IDS:
        raise bad
    rest = parts[2:]
    if rest == ["all", "pressure"]:
        return parts[1], "pressure", None
    if rest == ["all", "range"]:
        return parts[1], "range", None
    if rest == ["trial"]:
        return parts[1], "trial", None
    if rest == ["estimate"]:
        return parts[1], "estimate", None
    if rest == ["cmd", "lateral"]:
        return parts[1], "cmd_lateral", None
    if len(rest) == 2 and rest[0] in ("status", "alive") and _NAME.fullmatch(rest[1]):
        return parts[1], rest[0], rest[1]
    raise bad


#: The one payload type of each robot topic (the keyspace's: a consumer refuses any other).
TOPIC_TYPES = {"pressure": "PressureSample", "range": "RangeSample", "trial": "TrialEvent",
               "estimate": "Estimate", "cmd_lateral": "LateralCommand", "status": "ServiceStatus"}


def type_of_key(key: str) -> str | None:
    """The schema type a concrete key carries (``None``: a key of no message type, or outside the
    keyspace). A wildcard key expression is no key: ``None``."""
    if "*" in key or "$" in key:
        return None
    parts = key.split("/")
    if len(parts) == 4 and parts[:2] == [ROOT, "storage"] and parts[3] == "status":
        return "ServiceStatus"
    if len(parts) == 4 and parts[:2] == [ROOT, "formation"]:
        return {"spec": "FormationSpec", "state": "FormationState",
                "status": "ServiceStatus"}.get(parts[3])
    if len(parts) == 3 and parts[:2] == [ROOT, "models"]:
        return "ModelRecord"
    try:
        _, topic, _ = parse_robot_key(key)
    except KeyError_:
        return None
    return TOPIC_TYPES.get(topic)
