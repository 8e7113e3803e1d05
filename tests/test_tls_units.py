"""The pure parts of the TLS tooling: Zenoh log lines and their reasons, the refused
combinations of TLS settings, certificate names and id ranges, the access-control object."""

from __future__ import annotations

import argparse

import pytest

from agent.commands.certs import parse_ids, san
from agent.runtime.acl import mission_acl
from agent.runtime.bus import TlsFiles, ZenohSettings
from agent.runtime.tls import check_tls, tls_from_args
from agent.runtime.zenoh_log import parse, tls_reason
from protocol import ConfigError
from protocol import keys as keyexpr
from protocol.wire import mission_id_of_file

ROUTER_LINE = (
    "2026-12-15T12:51:35.221817Z  WARN acc-0 ThreadId(06) zenoh_link_tls::unicast: peer sent "
    "no certificates. Hint: increase the system open file limit."
)
PEER_LINE = (
    "2026-12-15T12:51:35.222170Z DEBUG ThreadId(01) zenoh::net::runtime::orchestrator: Unable "
    "to connect to configured peer tls/127.0.0.1:7447! received fatal alert: UnknownCA at "
    "/root/.cargo/git/checkouts/zenoh/io/zenoh-links/zenoh-link-tls/src/unicast.rs:226. "
    "Retry in 1s."
)


def test_zenoh_log_lines_are_parsed_without_rust_locations_or_misleading_hints():
    line = parse(ROUTER_LINE)
    assert (line.level, line.target) == ("WARN", "zenoh_link_tls::unicast")
    assert line.text == "peer sent no certificates."
    peer = parse(PEER_LINE)
    assert peer.level == "DEBUG"
    assert peer.text == (
        "Unable to connect to configured peer tls/127.0.0.1:7447! received fatal alert: "
        "UnknownCA Retry in 1s."
    )
    assert parse("cpf agent 1: transition to=CONNECT") is None


@pytest.mark.parametrize(
    ("text", "means"),
    [
        ("peer sent no certificates.", "without a certificate"),
        ("received fatal alert: CertificateRequired", "--tls-certificate"),
        ("invalid peer certificate: UnknownIssuer.", "not signed by our root CA"),
        ("received fatal alert: UnknownCA", "does not trust the CA"),
        ("invalid peer certificate: Expired", "expired"),
        ('certificate not valid for name "127.0.0.1"', "IP SAN"),
        ("received corrupt message of type InvalidContentType.", "plain TCP"),
    ],
)
def test_tls_refusals_say_what_they_mean(text, means):
    assert means in tls_reason(text)


def test_other_log_lines_are_not_refusals():
    assert tls_reason("Scouting delay elapsed before start conditions are met.") is None
    assert tls_reason("Unable to connect to any of [Single(tls/127.0.0.1:1)]!") is None


TLS = TlsFiles("ca.pem", "me.pem", "me.key")


@pytest.mark.parametrize(
    ("settings", "says"),
    [
        (ZenohSettings(connect=("tls/10.0.0.1:7447",)), "needs the mission's CA"),
        (ZenohSettings(connect=("tcp/10.0.0.1:7447",), tls=TLS), "no tls/ endpoint"),
        (
            ZenohSettings(listen=("tls/10.0.0.1:7448",), tls=TlsFiles("ca.pem")),
            "needs this node's certificate",
        ),
    ],
)
def test_tls_settings_that_cannot_work_are_refused_in_one_line(settings, says):
    with pytest.raises(ConfigError, match=says):
        check_tls(settings)
    check_tls(ZenohSettings(connect=("tls/10.0.0.1:7447",), tls=TLS))  # this one works


def test_tls_files_on_the_command_line_must_exist(tmp_path):
    args = argparse.Namespace(
        tls_root_ca=str(tmp_path / "ca.pem"), tls_certificate=None, tls_private_key=None
    )
    with pytest.raises(ConfigError, match="--tls-root-ca: no such file"):
        tls_from_args(args)
    (tmp_path / "ca.pem").write_text("x")
    assert tls_from_args(args).root_ca == str(tmp_path / "ca.pem")


def test_vehicle_ranges_are_bounded_before_anything_is_allocated():
    assert parse_ids("1-3,7") == (1, 2, 3, 7)
    for bad in ("1-1000000000000", "0", "5-2", "x"):
        with pytest.raises(ConfigError, match="--vehicles"):
            parse_ids(bad)


def test_hosts_become_ip_or_dns_names():
    assert san(["192.168.10.1", "gcs.local", "::1"]) == "IP:192.168.10.1,DNS:gcs.local,IP:::1"
    with pytest.raises(ConfigError, match="neither an IP address nor a host name"):
        san(["bad host"])


def test_the_acl_lets_each_vehicle_publish_only_its_own_keys(five_mission_path):
    acl = mission_acl([str(five_mission_path)])
    _, mid = mission_id_of_file(five_mission_path)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    by_subject = {}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            by_subject.setdefault(subject, []).extend(policy["rules"])
    v3 = [rules[r] for r in by_subject["vehicle-3"] if "put" in rules[r]["messages"]]
    keys3 = {k for r in v3 if r["flows"] == ["ingress"] for k in r["key_exprs"]}
    assert keys3 == {
        keyexpr.state(mid, 3),
        keyexpr.status(mid, 3),
        keyexpr.alive(mid, 3),
        keyexpr.cmd(mid),
    }
    op = {k for r in by_subject["operator"] if "put" in rules[r]["messages"]
          and "ingress" in rules[r]["flows"] for k in rules[r]["key_exprs"]}  # fmt: skip
    assert op == {keyexpr.cmd(mid)}


def test_the_log_reader_sorts_zenoh_lines_from_the_rest_and_syncs():
    import os

    from agent.runtime.zenoh_log import ZenohLog

    log_r, log_w = os.pipe()
    out_r, out_w = os.pipe()
    got = []
    log = ZenohLog(log_r, out_w, got.append, write_fd=log_w)
    chatter = PEER_LINE.replace("Unable to connect to configured peer", "Try to connect to")
    lines = [ROUTER_LINE, "cpf router: listening on tls/x", chatter, PEER_LINE]
    os.write(log_w, "\n".join(lines).encode() + b"\n")
    log.sync()
    assert log.verbose or [line.level for line in got] == ["WARN", "DEBUG"]  # no chatter
    assert os.read(out_r, 4096) == b"cpf router: listening on tls/x\n"
    assert len(log.tls_refusals()) == 2  # the router's and the peer's, with what they mean
    assert "UnknownCA" in log.tls_refusals()[-1] and "does not trust" in log.tls_refusals()[-1]
    os.close(log_w)
    log.join(2.0)
    os.close(out_r)
    os.close(out_w)


def test_without_openssl_cpf_certs_says_what_to_install(monkeypatch, tmp_path):
    import shutil

    from agent.commands.certs import make_certificates

    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(ConfigError, match="needs the openssl command"):
        make_certificates(tmp_path / "tls", (1,))
    assert not (tmp_path / "tls").exists()
