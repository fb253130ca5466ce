"""The spine's tools: ``lumocap record``, ``replay``, ``status`` and ``bench`` (SPEC §2).

``register(sub)`` adds the four subcommands to the umbrella parser; it stays
cheap (handlers import what they need).
"""
from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from .cli import add_json_option
from .errors import InputError

log = logging.getLogger(__name__)

BENCH_CHOICES = ("spine", "detect", "calibrate", "reconstruct", "track", "synth", "all")


def register(sub) -> None:
    p = sub.add_parser("record", help="record every stream of a studio into a session")
    p.add_argument("--config", required=True, help="studio TOML")
    p.add_argument("--out", required=True, help="session directory (continued if it exists)")
    p.add_argument("--seconds", type=float, default=None, help="stop after S seconds")
    p.add_argument("--publish", default=None,
                   help="status endpoint (default [studio] recorder_publish)")
    p.add_argument("--calibration", default=None, help="calibration file copied into the session")
    add_json_option(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="publish a recorded session on its studio's endpoints")
    p.add_argument("--session", required=True)
    p.add_argument("--speed", default="1", help="replay speed factor, or 'max' (default 1)")
    p.add_argument("--config", default=None,
                   help="studio TOML (default: the session's [studio] table)")
    p.add_argument("--wait", type=float, default=5.0,
                   help="seconds to wait for subscribers before starting (default 5)")
    p.add_argument("--topics", nargs="*", default=None,
                   help="topic prefixes to replay (default all but status/)")
    p.add_argument("--drain", type=float, default=10.0,
                   help="seconds allowed for queued messages to leave at the end (default 10)")
    add_json_option(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("status", help="one line per node from its status stream")
    p.add_argument("--config", required=True)
    p.add_argument("--timeout", type=float, default=3.0,
                   help="seconds to listen (nodes silent that long are listed as silent)")
    add_json_option(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("bench", help="benchmarks with same-run baselines")
    p.add_argument("names", nargs="*", default=["all"], choices=BENCH_CHOICES, metavar="NAME",
                   help=f"one or more of {', '.join(BENCH_CHOICES)} (default all)")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (for CI)")
    add_json_option(p)
    p.set_defaults(func=cmd_bench)


# --------------------------------------------------------------------------
# record
# --------------------------------------------------------------------------
def cmd_record(args) -> dict:
    from .config import load_config
    from .recorder import Recorder
    from .transport import install_signal_handlers

    cfg = load_config(args.config)
    if args.seconds is not None and args.seconds <= 0:
        raise InputError(f"--seconds must be positive, got {args.seconds}")
    if args.publish is not None:
        from .config import ENDPOINT_RE
        if not ENDPOINT_RE.match(args.publish):
            raise InputError(f"--publish {args.publish!r} is not a ZeroMQ endpoint")
    cal = args.calibration
    if cal is None and cfg.reconstruct.calibration:
        cand = Path(cfg.reconstruct.calibration)
        if not cand.is_absolute():
            cand = Path(args.config).resolve().parent / cand
        cal = cand if cand.is_file() else None
    stop = install_signal_handlers()
    try:
        rec = Recorder(cfg, args.out, publish=args.publish, calibration=cal)
    except OSError as e:
        raise InputError(f"{args.config}: {e}") from None
    print(f"recording {len(rec.endpoints)} endpoint(s) into {args.out}; status on {rec.publish}",
          file=sys.stderr, flush=True)

    def progress(s):
        print(f"  {s['seconds']:.0f} s: {s['recorded']} recorded, {s['rejected']} rejected, "
              f"{len(s['streams'])} streams", file=sys.stderr, flush=True)

    try:
        summary = rec.run(stop, args.seconds, progress)
    finally:
        rec.close()
        _term_context(1.0)
    print(f"recorded {summary['recorded']} messages in {len(summary['streams'])} streams "
          f"({summary['rejected']} rejected, {summary['lost']} lost) in {summary['seconds']:.1f} s "
          f"-> {args.out}")
    return summary


def _term_context(timeout_s: float) -> None:
    """Terminate the ZeroMQ context (flushing lingering messages), never waiting long."""
    import threading

    from .transport import context

    th = threading.Thread(target=context().term, daemon=True)
    th.start()
    th.join(timeout_s)


# --------------------------------------------------------------------------
# replay
# --------------------------------------------------------------------------
def parse_speed(text: str) -> float | None:
    """``"max"`` → None (as fast as possible), else a positive factor."""
    if str(text).lower() == "max":
        return None
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"--speed {text!r}: expected a positive number or 'max'") from None
    if not v > 0 or v == float("inf"):
        raise InputError(f"--speed {text!r}: expected a positive number or 'max'")
    return v


def session_config(reader, config_path: str | None):
    """Studio config of a replay: ``--config`` or the session's ``[studio]`` table."""
    from .config import config_from_dict, load_config

    if config_path:
        return load_config(config_path)
    table = reader.meta.get("studio")
    if not isinstance(table, dict):
        raise InputError(f"session {reader.path} has no [studio] table in session.toml; "
                         "give --config")
    return config_from_dict(table, f"{reader.path}/session.toml [studio]")


def topic_endpoint(cfg, topic: str) -> tuple[str, str] | None:
    """(connect endpoint, bind address) a topic is published on, or None when unknown."""
    kind, _, ident = topic.partition("/")
    if kind in ("dots", "frame"):
        for c in cfg.cameras:
            if c.id == ident:
                return c.publish, c.bind or c.publish
        return None
    sec = {"markers": cfg.reconstruct, "arm": cfg.tracker, "character": cfg.synth}.get(kind)
    if sec is None:
        return None
    return sec.publish, sec.bind or sec.publish


def wait_for_subscribers(pubs, timeout_s: float, settle_s: float = 0.3) -> bool:
    """Wait until every publisher has a subscriber connected (ZeroMQ's slow joiner).

    A socket monitor reports each completed handshake; ``settle_s`` more lets
    the subscriptions arrive.  Returns False when ``timeout_s`` passed first.
    """
    import zmq

    mons = [p.sock.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED) for p in pubs]
    pending = set(range(len(pubs)))
    t_end = time.monotonic() + timeout_s
    try:
        while pending and time.monotonic() < t_end:
            poller = zmq.Poller()
            for i in pending:
                poller.register(mons[i], zmq.POLLIN)
            for sock, _ in poller.poll(50):
                i = mons.index(sock)
                sock.recv_multipart()
                pending.discard(i)
    finally:
        for p, m in zip(pubs, mons):
            p.sock.disable_monitor()
            m.close(0)
    if not pending or timeout_s > 0:
        time.sleep(settle_s)
    return not pending


class ReplayPublisher:
    """A bound XPUB socket that never drops and never balloons.

    ``XPUB_NODROP`` makes a full queue (``hwm`` messages) push back on the
    sender instead of dropping; a subscriber that stops reading for
    ``send_timeout_ms`` costs that message (counted in ``dropped``), so a
    stuck peer cannot hang the replay.  The subscriptions arriving on the
    XPUB socket tell exactly when a subscriber has joined (slow joiner).
    """

    def __init__(self, endpoint: str, bind: str | None = None, hwm: int = 2000,
                 send_timeout_ms: int = 10000):
        import zmq

        from .transport import bound_socket

        self.endpoint = endpoint
        self.sock = bound_socket(zmq.XPUB, endpoint, bind, SNDHWM=hwm, XPUB_NODROP=1,
                                 SNDTIMEO=send_timeout_ms)
        self.sent = 0
        self.dropped = 0
        self.subscriptions = 0

    def poll_subscriptions(self) -> int:
        """Read the subscription messages waiting; returns how many subscribe frames came."""
        import zmq

        n = 0
        while True:
            try:
                msg = self.sock.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            if msg[:1] == b"\x01":
                n += 1
        self.subscriptions += n
        return n

    def send(self, topic: str, payload: bytes) -> None:
        import zmq

        try:
            self.sock.send_multipart([topic.encode(), payload], copy=False)
            self.sent += 1
        except zmq.Again:
            self.dropped += 1


def wait_for_replay_subscribers(pubs: list[ReplayPublisher], timeout_s: float) -> bool:
    """Wait until every publisher has received at least one subscription."""
    import zmq

    poller = zmq.Poller()
    for p in pubs:
        poller.register(p.sock, zmq.POLLIN)
    t_end = time.monotonic() + timeout_s
    while True:
        for p in pubs:
            p.poll_subscriptions()
        if all(p.subscriptions for p in pubs):
            return True
        left = t_end - time.monotonic()
        if left <= 0:
            return False
        poller.poll(min(50, left * 1000))


def cmd_replay(args) -> dict:
    from .sessions import SessionReader, replay_records
    from .transport import context, install_signal_handlers

    speed = parse_speed(args.speed)
    reader = SessionReader(args.session)
    cfg = session_config(reader, args.config)
    prefixes = args.topics
    topics = [t for t in reader.topics
              if (any(t.startswith(p) for p in prefixes) if prefixes
                  else not t.startswith("status/"))]
    routes: dict[str, tuple[str, str]] = {}
    skipped = []
    for t in topics:
        ep = topic_endpoint(cfg, t)
        if ep is None:
            skipped.append(t)
        else:
            routes[t] = ep
    if skipped:
        print(f"replay: no endpoint in the studio config for {skipped}; not replayed",
              file=sys.stderr)
    if not routes:
        raise InputError(f"session {args.session}: nothing to replay (streams {reader.topics})")
    pubs: dict[str, ReplayPublisher] = {}
    try:
        for ep, bind in sorted(set(routes.values())):
            try:
                pubs[ep] = ReplayPublisher(ep, bind=bind)
            except OSError as e:
                raise InputError(f"replay: {e}") from None
        joined = wait_for_replay_subscribers(list(pubs.values()), args.wait)
        if not joined:
            lonely = [ep for ep, p in pubs.items() if not p.subscriptions]
            print(f"replay: no subscriber on {lonely} after {args.wait} s; starting anyway",
                  file=sys.stderr)
        stop = install_signal_handlers()
        by_topic = {t: pubs[routes[t][0]] for t in routes}
        counts = dict.fromkeys(routes, 0)

        def send(topic, payload):
            by_topic[topic].send(topic, payload)
            counts[topic] += 1

        print(f"replaying {len(routes)} stream(s) of {args.session} on {len(pubs)} endpoint(s) "
              f"at {'max speed' if speed is None else f'x{speed:g}'}", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        n = replay_records(reader.records(list(routes)), send, speed=speed, stop=stop)
        elapsed = time.monotonic() - t0
    finally:
        for p in pubs.values():
            p.sock.close(linger=int(args.drain * 1000))
    t1 = time.monotonic()
    context().term()  # returns once the queued messages have left (or the linger ran out)
    drain = time.monotonic() - t1
    dropped = sum(p.dropped for p in pubs.values())
    summary = {"session": str(args.session), "sent": n - dropped, "dropped": dropped,
               "seconds": round(elapsed, 3), "drain_s": round(drain, 3),
               "per_s": n / elapsed if elapsed > 0 else None,
               "speed": "max" if speed is None else speed, "subscribers_joined": joined,
               "streams": counts, "skipped": skipped,
               "truncated_bytes": {k: v for k, v in reader.truncated.items() if v},
               "bad_records": {k: v for k, v in reader.bad_records.items() if v}}
    rate = f"{n / elapsed:.0f} msg/s" if elapsed > 0 else ""
    print(f"replayed {n - dropped} messages from {len(routes)} streams in {elapsed:.2f} s {rate}"
          + (f" ({dropped} dropped: a subscriber stopped reading)" if dropped else ""))
    return summary


# --------------------------------------------------------------------------
# status
# --------------------------------------------------------------------------
def status_endpoints(cfg) -> dict[str, str]:
    """Node name → endpoint of every status stream of a studio (recorder included)."""
    eps = dict(cfg.endpoints())
    eps["recorder"] = cfg.studio.recorder_publish
    return eps


def format_status(name: str, endpoint: str, msg: dict | None) -> str:
    if msg is None:
        return f"{name:<16} {endpoint:<26} silent"
    p50, p99 = msg["latency_p50_ms"], msg["latency_p99_ms"]
    lat = "latency -" if p50 != p50 else f"latency {p50:.1f}/{p99:.1f} ms"
    err = msg.get("last_error") or ""
    return (f"{name:<16} {endpoint:<26} {msg['src']:<14} role={msg['role']} "
            f"state={msg['state']} rate={msg['rate_hz']:.1f} Hz {lat} "
            f"drops={msg['dropped']} rejected={msg['rejected']} errors={msg['errors']}"
            + (f" last_error={err[:60]!r}" if err else ""))


def collect_status(cfg, timeout_s: float) -> list[dict]:
    """Latest status message per (endpoint, src) within ``timeout_s``; one entry per endpoint
    at least (``msg`` None when silent)."""
    from .messages import MessageError, decode
    from .transport import Subscriber

    eps = status_endpoints(cfg)
    by_ep: dict[str, list[str]] = {}
    for name, ep in eps.items():
        by_ep.setdefault(ep, []).append(name)
    subs = {ep: Subscriber(ep, ("status/",)) for ep in by_ep}
    latest: dict[str, dict[str, dict]] = {ep: {} for ep in by_ep}
    rejected = 0
    t_end = time.monotonic() + timeout_s
    try:
        import zmq

        poller = zmq.Poller()
        for s in subs.values():
            poller.register(s.sock, zmq.POLLIN)
        sock_ep = {s.sock: ep for ep, s in subs.items()}
        while time.monotonic() < t_end:
            if all(latest[ep] for ep in by_ep):
                break
            for sock, _ in poller.poll(50):
                ep = sock_ep[sock]
                try:
                    got = subs[ep].recv(0)
                    if got is None:
                        continue
                    msg = decode(got[1], "status")
                except MessageError as e:
                    rejected += 1
                    log.warning("bad status message from %s: %s", ep, e)
                    continue
                latest[ep][msg["src"]] = msg
    finally:
        for s in subs.values():
            s.close()
    out = []
    for ep, names in by_ep.items():
        name = "+".join(names)
        if not latest[ep]:
            out.append({"name": name, "endpoint": ep, "msg": None})
        for src, msg in sorted(latest[ep].items()):
            out.append({"name": name, "endpoint": ep, "msg": msg})
    return out


def cmd_status(args) -> dict:
    from .config import load_config

    cfg = load_config(args.config)
    if args.timeout <= 0:
        raise InputError(f"--timeout must be positive, got {args.timeout}")
    entries = collect_status(cfg, args.timeout)
    nodes = []
    for e in entries:
        print(format_status(e["name"], e["endpoint"], e["msg"]))
        m = e["msg"]
        row = {"name": e["name"], "endpoint": e["endpoint"], "silent": m is None}
        if m is not None:
            for k in ("src", "role", "state", "rate_hz", "latency_p50_ms", "latency_p99_ms",
                      "dropped", "rejected", "errors", "version"):
                row[k] = m[k]
            for k in ("last_error", "accepted", "recorded", "rejected_by_reason"):
                if k in m:
                    row[k] = m[k]
        nodes.append(row)
    silent = sum(r["silent"] for r in nodes)
    print(f"{len(nodes) - silent} node(s) reporting, {silent} silent", file=sys.stderr)
    return {"nodes": nodes}


# --------------------------------------------------------------------------
# bench
# --------------------------------------------------------------------------
def cmd_bench(args) -> dict:
    from . import bench

    avail = bench.available()
    names: list[str] = []
    for n in args.names:
        for m in (avail if n == "all" else [n]):
            if m not in avail:
                raise InputError(f"bench {m!r} is not available (its module "
                                 f"{bench.BENCHES[m]} does not exist yet; have {avail})")
            if m not in names:
                names.append(m)
    print(f"benches: {', '.join(names)}{' (quick)' if args.quick else ''}", file=sys.stderr,
          flush=True)
    rows = bench.run(names, args.quick)
    return {"rows": rows}
