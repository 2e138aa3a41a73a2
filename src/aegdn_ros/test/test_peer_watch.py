"""The executor's watch on one peer, on a fake clock: when an absence reads as a loss, and what it logs."""

from __future__ import annotations

from dataclasses import dataclass, field

from aegdn_ros.executor import PEER_LOSS_GRACE_S, _PeerWatch


@dataclass
class _Logger:
    lines: list[tuple[str, str]] = field(default_factory=list)

    def info(self, text: str) -> None:
        self.lines.append(("info", text))

    def error(self, text: str) -> None:
        self.lines.append(("error", text))


@dataclass
class _Node:
    logger: _Logger = field(default_factory=_Logger)

    def get_logger(self) -> _Logger:
        return self.logger


class _Peer:
    def __init__(self) -> None:
        self.present = False
        self.now_s = 100.0
        self.node = _Node()
        self.watch = _PeerWatch("the detector", lambda: self.present, self.node, clock=lambda: self.now_s)  # type: ignore[arg-type]

    def after(self, seconds: float) -> _Peer:
        self.now_s += seconds
        return self


def test_a_peer_never_seen_is_timed_from_the_first_pick_look_not_from_the_idle_watch() -> None:
    peer = _Peer()
    for _ in range(10):  # the idle watch looks for a long while before the first pick
        assert not peer.after(PEER_LOSS_GRACE_S).watch.lost(idle=True)
    assert not peer.watch.lost(), "a pick's first look after a long idle wait read a never-seen peer as lost"
    assert not peer.after(PEER_LOSS_GRACE_S / 2).watch.lost()
    peer.present = True  # discovered late, within the grace
    assert not peer.after(0.1).watch.lost()
    assert peer.node.logger.lines == []


def test_a_peer_never_seen_is_lost_once_a_pick_has_looked_for_the_grace_and_stays_quiet() -> None:
    peer = _Peer()
    assert not peer.watch.lost()
    assert peer.after(PEER_LOSS_GRACE_S).watch.lost()
    assert peer.after(PEER_LOSS_GRACE_S).watch.lost(idle=True), "once lost, the idle watch still reports the loss"
    assert peer.node.logger.lines == [], "a peer never seen is not announced as lost"


def test_a_peer_seen_then_gone_is_lost_after_the_grace_even_while_idle_and_logged_once_each_way() -> None:
    peer = _Peer()
    peer.present = True
    assert not peer.watch.lost(idle=True)
    peer.present = False
    assert not peer.after(1.0).watch.lost(idle=True)  # the absence is timed from this first look that missed it
    assert not peer.after(PEER_LOSS_GRACE_S - 0.1).watch.lost(idle=True)
    assert peer.after(0.2).watch.lost(idle=True)
    assert peer.after(5.0).watch.lost()
    peer.present = True
    assert not peer.after(0.1).watch.lost(idle=True)
    kinds = [kind for kind, _ in peer.node.logger.lines]
    assert kinds == ["error", "info"], peer.node.logger.lines
    assert "lost" in peer.node.logger.lines[0][1]
    assert "is back" in peer.node.logger.lines[1][1]


def test_a_short_gap_after_being_seen_is_not_a_loss() -> None:
    peer = _Peer()
    peer.present = True
    assert not peer.watch.lost()
    peer.present = False
    assert not peer.after(PEER_LOSS_GRACE_S * 0.9).watch.lost()
    peer.present = True
    assert not peer.after(0.1).watch.lost()
    peer.present = False
    assert not peer.after(PEER_LOSS_GRACE_S * 0.9).watch.lost(), "the absence clock restarts after each return"
    assert peer.node.logger.lines == []
