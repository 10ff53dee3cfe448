"""sd_notify: the assignments systemd expects arrive on a real unix datagram socket; nothing raises."""

import os
import socket

import pytest

from companion.service import sdnotify


@pytest.fixture
def notify_socket(tmp_path, monkeypatch):
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    yield sock
    sock.close()


def _received(sock) -> str:
    return sock.recv(4096).decode()


def test_ready_watchdog_status_stopping_arrive(notify_socket):
    assert sdnotify.ready()
    assert _received(notify_socket) == "READY=1"
    assert sdnotify.watchdog()
    assert _received(notify_socket) == "WATCHDOG=1"
    assert sdnotify.status("filtering, h_min 0.42 m^2")
    assert _received(notify_socket) == "STATUS=filtering, h_min 0.42 m^2"
    assert sdnotify.stopping()
    assert _received(notify_socket) == "STOPPING=1"
    assert sdnotify.extend_timeout(2.5)
    assert _received(notify_socket) == "EXTEND_TIMEOUT_USEC=2500000"


def test_ready_with_status_is_one_datagram(notify_socket):
    assert sdnotify.ready("links up")
    assert _received(notify_socket) == "READY=1\nSTATUS=links up"


def test_status_text_cannot_inject_assignments(notify_socket):
    sdnotify.status("bad\nREADY=1")
    assert _received(notify_socket) == "STATUS=bad READY=1"


def test_abstract_namespace_socket(monkeypatch):
    name = f"safer-splat-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert sdnotify.watchdog()
        assert _received(sock) == "WATCHDOG=1"
    finally:
        sock.close()


def test_no_op_without_notify_socket(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sdnotify.notify("READY=1") is False
    assert sdnotify.ready() is False and sdnotify.watchdog() is False


def test_send_errors_return_false_and_never_raise(tmp_path, monkeypatch):
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens"))
    assert sdnotify.watchdog() is False
    monkeypatch.setenv("NOTIFY_SOCKET", "vsock:2:1234")
    assert sdnotify.watchdog() is False


def test_full_receive_queue_drops_the_ping_instead_of_blocking(notify_socket):
    sent = 0
    while sdnotify.notify("WATCHDOG=1" + "x" * 4000) and sent < 100_000:
        sent += 1
    assert 0 < sent < 100_000  # it stopped sending (False) when the queue was full, and did not hang


@pytest.mark.parametrize("env,expected", [
    ({"WATCHDOG_USEC": "2000000"}, 2.0),
    ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid())}, 0.5),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
    ({"WATCHDOG_USEC": "0"}, None),
    ({"WATCHDOG_USEC": "two"}, None),
    ({}, None),
])
def test_watchdog_interval(env, expected):
    assert sdnotify.watchdog_interval_s(env) == expected
