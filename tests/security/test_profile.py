"""The secure profile's pieces without a network: certificates, rules, options, CLI checks."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from stlfleet.launcher.run import plan_children
from stlfleet.planner.scenario import load_scenario
from stlfleet.protocol.certs import write_fleet_certs
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.security import (
    RobotKeys,
    SecureProfile,
    SecurityError,
    access_control,
    fleet_roles,
)
from stlfleet.protocol.transport import TransportOptions
from tests.support import REPO

ROOT = Path(__file__).resolve().parents[2]
VINEYARD = ROOT / "scenarios" / "vineyard.toml"


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs") / "fleet"
    write_fleet_certs(d, "vineyard", [1, 2, 3])
    return d


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_certs_one_per_role_signed_by_the_fleet_ca_keys_private(certs: Path) -> None:
    ca = _cert(certs / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert stat.S_IMODE(certs.stat().st_mode) == 0o700
    assert stat.S_IMODE((certs / "ca.key").stat().st_mode) == 0o600
    for role in fleet_roles([1, 2, 3]):
        cert = _cert(certs / f"{role}.pem")
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        assert cert.subject.get_attributes_for_oid(NameOID.ORGANIZATION_NAME)[0].value == "vineyard"
        cert.verify_directly_issued_by(ca)  # raises if not signed by the fleet CA
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        assert stat.S_IMODE((certs / f"{role}.key").stat().st_mode) == 0o600
    manifest = json.loads((certs / "fleet.json").read_text())
    assert manifest["fleet"] == "vineyard" and manifest["agents"] == [1, 2, 3]


def test_certs_refuse_a_directory_of_something_else_and_existing_certs(
    tmp_path: Path, certs: Path
) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(SecurityError, match=r"not empty and holds no fleet\.json \(notes\.txt\)"):
        write_fleet_certs(tmp_path, "v", [1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    with pytest.raises(SecurityError, match="already holds fleet certificates; use --force"):
        write_fleet_certs(certs, "vineyard", [1, 2, 3])
    with pytest.raises(SecurityError, match="is not a directory"):
        write_fleet_certs(tmp_path / "notes.txt", "v", [1])


def test_rules_give_each_role_only_its_keys() -> None:
    acl = access_control(Keys("fl"), fleet_roles([1, 2]))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    granted = {}
    for p in acl["policies"]:
        for rule in p["rules"]:
            r = rules[rule]
            if "ingress" in r["flows"] and "put" in r["messages"]:
                for s in p["subjects"]:
                    for cn in subjects[s]:
                        granted.setdefault(cn, []).extend(r["key_exprs"])
    assert granted == {
        "console": ["fl/human/command", "fl/human/stop"],
        "gateway": ["fl/pose/*"],
        "sim": ["fl/clock", "fl/mocap/raw/*"],
        "driver": ["fl/clock"],
        "agent1": ["fl/agent/1/*"],
        "agent2": ["fl/agent/2/*"],
    }
    with pytest.raises(SecurityError, match="unknown role 'root'"):
        access_control(Keys("fl"), ["root"])


def test_profile_load_names_what_is_missing(tmp_path: Path, certs: Path) -> None:
    p = SecureProfile.load(certs, "agent2", "fl")
    assert p.certificate == certs / "agent2.pem" and p.roles()[-1] == "agent3"
    tls = p.zenoh_settings()["transport/link/tls"]
    assert tls["enable_mtls"] and tls["root_ca_certificate"] == str(certs / "ca.pem")
    with pytest.raises(SecurityError, match="no certificate for 'agent4'"):
        SecureProfile.load(certs, "agent4")
    with pytest.raises(SecurityError, match=r"has no fleet\.json"):
        SecureProfile.load(tmp_path, "sim")
    with pytest.raises(SecurityError, match="is not a directory"):
        SecureProfile.load(tmp_path / "nope", "sim")


def test_secure_options_refuse_plain_endpoints(certs: Path, tmp_path: Path) -> None:
    prof = SecureProfile.load(certs, "sim")
    with pytest.raises(ValueError, match=r"endpoint 'tcp/127\.0\.0\.1:7447' is not tls"):
        TransportOptions(connect=("tcp/127.0.0.1:7447",), secure=prof)
    TransportOptions(listen=("tls/127.0.0.1:7447",), secure=prof).config()
    file = tmp_path / "z.json5"  # a config file cannot add a plain listener behind the profile
    file.write_text('{listen: {endpoints: {peer: ["tcp/0.0.0.0:7447"]}}}')
    with pytest.raises(ValueError, match=r"endpoint 'tcp/0\.0\.0\.0:7447' is not tls"):
        TransportOptions(config_file=str(file), secure=prof).config()


def test_a_secure_run_gives_every_child_tls_endpoints_and_its_certificates(
    tmp_path: Path, certs: Path
) -> None:
    sc = load_scenario(VINEYARD)
    kids = plan_children(
        VINEYARD, sc, tmp_path, "fl", ("127.0.0.1", 7447), False, 10, secure=certs, live_view=True
    )
    assert len(kids) == 7
    for kid in kids:
        argv = kid.argv
        assert argv[argv.index("--secure") + 1] == str(certs), kid.name
        assert argv[argv.index("--listen") + 1].startswith("tls/127.0.0.1:"), kid.name
        assert argv[argv.index("--connect") + 1] == "tls/127.0.0.1:7447", kid.name


def _stlfleet(*args: str) -> subprocess.CompletedProcess[str]:
    """Run the CLI; stderr with rich's line wrapping undone."""
    r = subprocess.run(
        [sys.executable, "-m", "stlfleet", *args], capture_output=True, text=True, timeout=60
    )
    r.stderr = " ".join(r.stderr.split())
    return r


def test_cli_certs_and_secure_errors(tmp_path: Path, certs: Path) -> None:
    out = tmp_path / "c"
    r = _stlfleet("certs", str(out), "--fleet", "vineyard", "--scenario", "vineyard")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "fleet.json").read_text())["agents"] == [1, 2, 3]
    r = _stlfleet("certs", str(out), "--fleet", "vineyard", "--agents", "2")
    assert r.returncode == 2 and "already holds fleet certificates" in r.stderr
    # a role the directory has no certificate for, and a plain endpoint: exit 2 before any I/O
    r = _stlfleet("agent", "--id", "7", "-s", "vineyard", "--secure", str(out))
    assert r.returncode == 2 and "no certificate for 'agent7'" in r.stderr, r.stderr
    r = _stlfleet(
        "console", "-s", "vineyard", "--from-scenario", "--secure", str(out),
        "--connect", "tcp/127.0.0.1:9",
    )  # fmt: skip
    assert r.returncode == 2 and "is not tls" in r.stderr, r.stderr


def test_ros2_robots_add_their_drivers_and_the_bridge_with_their_keys(tmp_path: Path) -> None:
    robots = [RobotKeys(1, "robot1/cmd_vel", "robot1/pose"), RobotKeys(3, "site/r3/cmd_vel")]
    acl = access_control(Keys("fl"), fleet_roles([1, 3], robots), robots)
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["put-robot1"]["key_exprs"] == ["robot1/cmd_vel"]
    assert rules["put-robot3"]["key_exprs"] == ["site/r3/cmd_vel"]
    assert rules["put-bridge"]["key_exprs"] == ["robot1/pose"]
    for rule in ("read", "egress"):  # everyone may read them and send on them
        assert rules[rule]["key_exprs"] == [
            "fl/**",
            "robot1/cmd_vel",
            "robot1/pose",
            "site/r3/cmd_vel",
        ]
    d = tmp_path / "ros"
    write_fleet_certs(d, "vineyard", [1, 3], robots=robots)
    p = SecureProfile.load(d, "robot3", "fl")
    assert p.robots == tuple(robots) and p.roles()[-3:] == ("robot1", "robot3", "bridge")
    with pytest.raises(SecurityError, match=r"no certificate for 'robot2'"):
        SecureProfile.load(d, "robot2")
    manifest = json.loads((d / "fleet.json").read_text())
    manifest["robots"][1]["cmd_vel_key"] = "robot/*/cmd_vel"
    (d / "fleet.json").write_text(json.dumps(manifest))
    with pytest.raises(SecurityError, match=r"robots\[1\]\.cmd_vel_key: must be a concrete"):
        SecureProfile.load(d, "robot3")


def test_a_secure_run_with_ros2_robots_needs_certificates_made_for_its_deployment(
    tmp_path: Path, certs: Path
) -> None:
    dep = str(REPO / "deployments" / "vineyard-ros2.toml")
    run = ("run", "vineyard", "--realtime", "--steps", "5", "--deployment", dep, "--secure")
    r = _stlfleet(*run, str(certs), "--out", str(tmp_path / "r"))
    assert r.returncode == 2 and "no certificate for 'robot1'" in r.stderr, r.stderr
    other = tmp_path / "other"  # certificates for a deployment with other keys
    (tmp_path / "other.toml").write_text(
        Path(dep).read_text().replace('"robot2/cmd_vel"', '"site/robot2/cmd_vel"')
    )
    made = _stlfleet(
        "certs", str(other), "--fleet", "v", "-s", "vineyard", "--deployment",
        str(tmp_path / "other.toml"),
    )  # fmt: skip
    assert made.returncode == 0 and "ROS 2 robots 1, 2, 3" in made.stderr
    r = _stlfleet(*run, str(other), "--out", str(tmp_path / "r"))
    assert r.returncode == 2 and "made for other robot keys" in r.stderr, r.stderr
    r = _stlfleet("certs", str(tmp_path / "x"), "--fleet", "v", "-n", "3", "--deployment", dep)
    assert r.returncode == 2 and "--deployment needs --scenario" in r.stderr, r.stderr
