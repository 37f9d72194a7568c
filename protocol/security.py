"""The secure profile of a fleet: TLS with a fleet CA, mutual authentication and access control
by certificate common name, as Zenoh settings (plain dicts; the transport inserts them).

A certificate directory (written by ``stlfleet certs``, see :mod:`protocol.certs`) holds::

    fleet.json        what the directory is: fleet name, agent ids, roles
    ca.pem            the fleet CA certificate (trust anchor of every process)
    ca.key            the CA's private key (only needed to issue more certificates)
    <role>.pem/.key   one certificate and key per process, common name = role

Roles are ``console``, ``gateway``, ``sim``, ``driver``, ``viewer``, ``launcher`` and
``agent<i>``; a fleet with ROS 2 robots (certificates made with a deployment file) adds
``robot<i>``, the ``stlfleet driver`` of agent *i*'s robot, and ``bridge``, the ROS 2 side
(zenoh-bridge-ros2dds or rmw_zenoh on the robots). Every process accepts, on its own ingress,
only what the sender's role may publish in the fleet ``<fleet>`` (:func:`access_control`):

- ``console``: human commands (``<fleet>/human/command``);
- ``agent<i>``: agent *i*'s keys (``<fleet>/agent/<i>/*``: plan, M-value, cmd_vel, …) and its
  liveliness token;
- ``gateway``: validated poses (``<fleet>/pose/*``) and its liveliness token;
- ``sim``: the clock and raw mocap samples; ``driver``: the clock;
- ``robot<i>``: the Twist key of robot *i* (its ``cmd_vel_key``); ``bridge``: the robots' pose
  keys (``pose_key``); these keys lie outside ``<fleet>/**`` and are named in ``fleet.json``;
- every role: subscriptions, queries and liveliness queries on ``<fleet>/**`` and on the
  robots' keys.

A role may also delete, and serve queries on, the keys it may put.

Anything else is denied (``default_permission: deny``). A peer without a certificate of the
fleet CA never gets a link: every endpoint is ``tls/`` with ``enable_mtls``, and Zenoh opens
and accepts TLS links only (``transport/link/protocols``), even to peers found by scouting.

Pure apart from reading ``fleet.json`` and checking that files exist; no zenoh import.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stlfleet.protocol.keys import Keys

__all__ = [
    "BRIDGE_ROLE",
    "FIXED_ROLES",
    "MANIFEST",
    "MANIFEST_FORMAT",
    "SECURE_PROTOCOLS",
    "RobotKeys",
    "SecureProfile",
    "SecurityError",
    "access_control",
    "agent_role",
    "fleet_roles",
    "robot_role",
    "tls_settings",
]

MANIFEST = "fleet.json"
MANIFEST_FORMAT = "stlfleet-certs/1"
FIXED_ROLES: tuple[str, ...] = ("console", "gateway", "sim", "driver", "viewer", "launcher")
"""Roles with one certificate per fleet; agents add ``agent<i>``."""
SECURE_PROTOCOLS: tuple[str, ...] = ("tls",)
"""Endpoint protocols that carry the fleet certificates (and so the common names)."""

BRIDGE_ROLE = "bridge"
"""The ROS 2 side of a fleet with ROS 2 robots: it publishes the robots' poses."""
_ROLE_RE = re.compile(r"(agent|robot)(0|[1-9][0-9]{0,8})|" + "|".join((*FIXED_ROLES, BRIDGE_ROLE)))
_READ = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query")
_OWN = ("put", "delete", "declare_queryable", "reply")
"""What a role may do on the keys it owns: publish them, and answer queries on them."""
_ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)


class SecurityError(ValueError):
    """A certificate directory or role that cannot make a secure profile (says which and why)."""


def agent_role(agent: int) -> str:
    """The role (certificate common name) of agent ``agent``: ``agent<id>``."""
    Keys().alive_agent(agent)  # validates the id
    return f"agent{agent}"


def robot_role(agent: int) -> str:
    """The role of the ``stlfleet driver`` of agent ``agent``'s ROS 2 robot: ``robot<id>``."""
    Keys().alive_agent(agent)  # validates the id
    return f"robot{agent}"


@dataclass(frozen=True)
class RobotKeys:
    """The Zenoh keys of one ROS 2 robot (from a deployment file): the Twist its driver puts
    on ``cmd_vel_key`` and the pose the bridge puts on ``pose_key`` (None: poses come from
    motion capture)."""

    agent: int
    cmd_vel_key: str
    pose_key: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"agent": self.agent, "cmd_vel_key": self.cmd_vel_key, "pose_key": self.pose_key}

    def key_exprs(self) -> list[str]:
        return [self.cmd_vel_key, *([self.pose_key] if self.pose_key else [])]


def fleet_roles(agents: Sequence[int], robots: Sequence[RobotKeys] = ()) -> tuple[str, ...]:
    """Every role of a fleet with these agent ids (and ROS 2 robots), fixed roles first."""
    extra = (*(robot_role(r.agent) for r in robots), BRIDGE_ROLE) if robots else ()
    return (*FIXED_ROLES, *(agent_role(a) for a in sorted(set(agents))), *extra)


def _publish_rights(
    keys: Keys, role: str, robots: Sequence[RobotKeys] = ()
) -> tuple[list[str], list[str]]:
    """(keys ``role`` may put, liveliness tokens it may declare) in the fleet of ``keys``."""
    f = keys.fleet
    if role == BRIDGE_ROLE:
        return [r.pose_key for r in robots if r.pose_key], []
    if role.startswith("robot"):
        i = int(role.removeprefix("robot"))
        return [r.cmd_vel_key for r in robots if r.agent == i], []
    if role == "console":
        return [keys.human_command(), keys.stop()], []
    if role == "gateway":
        return [keys.poses()], [keys.alive_gateway()]
    if role == "sim":
        return [keys.clock(), keys.mocap_raws()], []
    if role == "driver":
        return [keys.clock()], []
    if role == "launcher":
        return [], [f"{f}/alive/launcher"]
    if role.startswith("agent"):
        i = int(role.removeprefix("agent"))
        return [f"{f}/agent/{i}/*"], [keys.alive_agent(i)]
    return [], []  # viewer: reads only


def access_control(
    keys: Keys, roles: Sequence[str], robots: Sequence[RobotKeys] = ()
) -> dict[str, Any]:
    """The Zenoh ``access_control`` section of the fleet of ``keys`` whose members are ``roles``.

    Default deny. Every member may send anything to every member (egress) and subscribe /
    query on ``<fleet>/**`` and the ``robots``' keys; on ingress each member may put, delete,
    reply and declare queryables (and liveliness tokens) only on its role's keys (see the
    module docstring). Subjects are certificate common names, so the links must be TLS with
    mutual authentication.
    """
    roles = list(dict.fromkeys(roles))
    for role in roles:
        if not isinstance(role, str) or _ROLE_RE.fullmatch(role) is None:
            raise SecurityError(
                f"unknown role {role!r} (expected one of {FIXED_ROLES}, agent<id>, robot<id> or "
                f"{BRIDGE_ROLE})"
            )
    everything = [keys.everything(), *dict.fromkeys(k for r in robots for k in r.key_exprs())]
    rules: list[dict[str, Any]] = [
        {
            "id": "egress",
            "messages": list(_ALL_MESSAGES),
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": everything,
        },
        {
            "id": "read",
            "messages": list(_READ),
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": everything,
        },
    ]
    subjects: list[dict[str, Any]] = [{"id": "members", "cert_common_names": roles}]
    policies: list[dict[str, Any]] = [
        {"id": "members", "rules": ["egress", "read"], "subjects": ["members"]}
    ]
    for role in roles:
        puts, tokens = _publish_rights(keys, role, robots)
        ids = []
        if puts:
            ids.append(f"put-{role}")
            rules.append(
                {
                    "id": f"put-{role}",
                    "messages": list(_OWN),
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": puts,
                }
            )
        if tokens:
            ids.append(f"token-{role}")
            rules.append(
                {
                    "id": f"token-{role}",
                    "messages": ["liveliness_token"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": tokens,
                }
            )
        if ids:
            subjects.append({"id": role, "cert_common_names": [role]})
            policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def tls_settings(ca: Path, certificate: Path, key: Path) -> dict[str, Any]:
    """The Zenoh ``transport/link/tls`` section: this process's certificate on both sides of
    every link, the fleet CA as the only trust anchor, mutual TLS.

    Peers are identified by the common name the fleet CA signed, not by host name: processes
    dial addresses learnt by gossip, so ``verify_name_on_connect`` is off (the chain is still
    checked against the fleet CA).
    """
    return {
        "root_ca_certificate": str(ca),
        "listen_certificate": str(certificate),
        "listen_private_key": str(key),
        "connect_certificate": str(certificate),
        "connect_private_key": str(key),
        "enable_mtls": True,
        "verify_name_on_connect": False,
        "close_link_on_expiration": True,
    }


def _read_manifest(directory: Path) -> dict[str, Any]:
    path = directory / MANIFEST
    if not directory.is_dir():
        raise SecurityError(
            f"secure profile: {directory} is not a directory (create one with "
            f"`stlfleet certs {directory} --fleet NAME --agents N`)"
        )
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SecurityError(
            f"secure profile: {directory} has no {MANIFEST}; it is not a certificate directory "
            f"of `stlfleet certs`"
        ) from None
    except (OSError, ValueError) as exc:
        raise SecurityError(f"secure profile: cannot read {path}: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise SecurityError(f"secure profile: {path} is not a {MANIFEST_FORMAT} manifest")
    agents = data.get("agents")
    if not isinstance(agents, list) or not all(
        isinstance(a, int) and not isinstance(a, bool) for a in agents
    ):
        raise SecurityError(f"secure profile: {path}: 'agents' must be a list of agent ids")
    if not isinstance(data.get("fleet"), str):
        raise SecurityError(f"secure profile: {path}: 'fleet' must be a string")
    data["robots"] = _robots(data.get("robots", []), path, agents)
    return data


def _robot_key(value: Any, where: str, optional: bool = False) -> str | None:
    if value is None and optional:
        return None
    if not isinstance(value, str) or not value or "*" in value or "$" in value:
        raise SecurityError(f"{where}: must be a concrete Zenoh key, got {value!r}")
    return value


def _robots(raw: Any, path: Path, agents: Sequence[int]) -> tuple[RobotKeys, ...]:
    """The ``robots`` of a manifest (absent in a fleet without ROS 2 robots)."""
    if not isinstance(raw, list):
        raise SecurityError(f"secure profile: {path}: 'robots' must be a list")
    out: list[RobotKeys] = []
    for i, r in enumerate(raw):
        where = f"secure profile: {path}: robots[{i}]"
        if not isinstance(r, dict) or not isinstance(r.get("agent"), int):
            raise SecurityError(f"{where}: needs an integer 'agent'")
        if r["agent"] not in agents or any(o.agent == r["agent"] for o in out):
            raise SecurityError(f"{where}.agent: {r['agent']} is not one agent of 'agents'")
        cmd = _robot_key(r.get("cmd_vel_key"), f"{where}.cmd_vel_key")
        pose = _robot_key(r.get("pose_key"), f"{where}.pose_key", optional=True)
        out.append(RobotKeys(r["agent"], str(cmd), pose))
    return tuple(out)


@dataclass(frozen=True)
class SecureProfile:
    """The secure profile of one process: its role, the certificate directory and the key
    prefix of the fleet it joins. :meth:`load` checks the directory; :meth:`zenoh_settings`
    gives the Zenoh config sections (key path → value) to insert."""

    directory: Path
    role: str
    prefix: str = "stlfleet"
    fleet_name: str = ""
    agents: tuple[int, ...] = ()
    robots: tuple[RobotKeys, ...] = ()

    @classmethod
    def load(cls, directory: Path | str, role: str, prefix: str = "stlfleet") -> SecureProfile:
        """The profile of ``role`` from a directory of ``stlfleet certs``; SecurityError naming
        the missing or bad file otherwise."""
        directory = Path(directory).resolve()
        Keys(prefix)  # validates the prefix
        data = _read_manifest(directory)
        agents = tuple(sorted(set(data["agents"])))
        robots = data["robots"]
        if role not in fleet_roles(agents, robots):
            raise SecurityError(
                f"secure profile: {directory} has no certificate for {role!r} (it has "
                f"{', '.join(fleet_roles(agents, robots))}); regenerate it with `stlfleet certs`"
                + ("" if robots or not role.startswith("robot") else " --deployment FILE")
            )
        profile = cls(directory, role, prefix, data["fleet"], agents, robots)
        for path in (profile.ca, profile.certificate, profile.key):
            if not path.is_file():
                raise SecurityError(f"secure profile: {path} is missing")
        return profile

    @property
    def ca(self) -> Path:
        return self.directory / "ca.pem"

    @property
    def certificate(self) -> Path:
        return self.directory / f"{self.role}.pem"

    @property
    def key(self) -> Path:
        return self.directory / f"{self.role}.key"

    def roles(self) -> tuple[str, ...]:
        """Every role with a certificate in the directory."""
        return fleet_roles(self.agents, self.robots)

    def zenoh_settings(self) -> dict[str, Any]:
        """Zenoh config sections (``/``-separated key → value): links of TLS only (Zenoh then
        neither accepts nor opens any other, not even to a peer found by scouting), the TLS
        settings and access control."""
        return {
            "transport/link/protocols": list(SECURE_PROTOCOLS),
            "transport/link/tls": tls_settings(self.ca, self.certificate, self.key),
            "access_control": access_control(Keys(self.prefix), self.roles(), self.robots),
        }
