#!/usr/bin/env python3
"""Malformed bodies against gRPC ports, raw HTTP/2 (h2).

Usage: malformed.py COORD LEARNER GATEWAY TOKEN LEARNER_TOKEN ACTOR_TOKEN [OUT.json]
Needs h2 and grpcio (a venv: `python3 -m venv V && V/bin/pip install h2 grpcio`); the ports are a
running learner (`--listen`, `--actor-listen` = GATEWAY) and a coordinator on it. Not run by CI: the
drills assume no HTTP/2 library.
Each case: one fresh connection, one request, the answer read within a bound. A case passes
when the server refuses (HTTP 4xx, or a gRPC status other than OK), answers within the bound,
and a health check afterwards still answers SERVING.
"""
import json
import socket
import struct
import sys
import time

import h2.config
import h2.connection
import h2.events

BOUND = 15.0  # s: past the body deadline (10 s default), well under "hangs"


def frame(payload, flag=0, length=None):
    n = len(payload) if length is None else length
    return bytes([flag]) + struct.pack(">I", n) + payload


def varint(n):
    out = b""
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out += bytes([b | 0x80])
        else:
            return out + bytes([b])


def ld(field, data):
    return varint(field << 3 | 2) + varint(len(data)) + data


class Answer:
    def __init__(self):
        self.status = None
        self.headers = {}
        self.trailers = {}
        self.data = b""
        self.reset = None
        self.goaway = None
        self.closed = False
        self.timeout = False
        self.elapsed = 0.0

    def grpc_status(self):
        for h in (self.trailers, self.headers):
            if "grpc-status" in h:
                return int(h["grpc-status"])
        return None

    def summary(self):
        parts = []
        if self.status is not None:
            parts.append(f"http {self.status}")
        gs = self.grpc_status()
        if gs is not None:
            msg = self.trailers.get("grpc-message", self.headers.get("grpc-message", ""))
            parts.append(f"grpc {gs} {msg[:90]!r}")
        if self.reset is not None:
            parts.append(f"RST_STREAM {self.reset}")
        if self.goaway is not None:
            parts.append(f"GOAWAY {self.goaway}")
        if self.closed:
            parts.append("closed")
        if self.timeout:
            parts.append("TIMEOUT")
        parts.append(f"{self.elapsed:.2f}s")
        return ", ".join(parts)


def request(addr, method="POST", path="/", headers=None, body=b"", end=True, raw_after_headers=None,
            extra=None, settings=None, bound=BOUND):
    host, port = addr.rsplit(":", 1)
    a = Answer()
    t0 = time.time()
    s = socket.create_connection((host, int(port)), timeout=5)
    s.settimeout(0.5)
    conn = h2.connection.H2Connection(h2.config.H2Configuration(client_side=True, header_encoding="utf-8",
                                                                 validate_outbound_headers=False,
                                                                 normalize_outbound_headers=False,
                                                                 validate_inbound_headers=False))
    conn.initiate_connection()
    if settings:
        conn.update_settings(settings)
    hs = [(":method", method), (":scheme", "http"), (":path", path), (":authority", addr)]
    hs += headers or []
    sid = conn.get_next_available_stream_id()
    conn.send_headers(sid, hs, end_stream=(end and not body and raw_after_headers is None))
    if body:
        # Past the flow-control window the rest is sent as the window opens.
        pending = body
    else:
        pending = b""
    s.sendall(conn.data_to_send())
    if raw_after_headers is not None:
        s.sendall(raw_after_headers)
    if extra:
        extra(conn, sid, s)
    ended = not pending and (not end or True)
    sent_end = not (end and pending)
    while time.time() - t0 < bound:
        if pending:
            window = min(conn.local_flow_control_window(sid), conn.max_outbound_frame_size)
            if window > 0:
                chunk, pending = pending[:window], pending[window:]
                conn.send_data(sid, chunk, end_stream=(end and not pending))
                if end and not pending:
                    sent_end = True
                s.sendall(conn.data_to_send())
        try:
            data = s.recv(65536)
        except socket.timeout:
            continue
        except OSError:
            a.closed = True
            break
        if not data:
            a.closed = True
            break
        try:
            events = conn.receive_data(data)
        except Exception as e:  # a frame h2 will not take is an answer too
            a.goaway = f"client-side protocol error {type(e).__name__}"
            break
        done = False
        for ev in events:
            if isinstance(ev, h2.events.ResponseReceived) and ev.stream_id == sid:
                a.headers = dict(ev.headers)
                a.status = int(a.headers.get(":status", 0))
            elif isinstance(ev, h2.events.TrailersReceived) and ev.stream_id == sid:
                a.trailers = dict(ev.headers)
            elif isinstance(ev, h2.events.DataReceived) and ev.stream_id == sid:
                a.data += ev.data
                conn.acknowledge_received_data(ev.flow_controlled_length, sid)
            elif isinstance(ev, h2.events.StreamEnded) and ev.stream_id == sid:
                done = True
            elif isinstance(ev, h2.events.StreamReset) and ev.stream_id == sid:
                a.reset = ev.error_code
                done = True
            elif isinstance(ev, h2.events.ConnectionTerminated):
                a.goaway = ev.error_code
                done = True
        out = conn.data_to_send()
        if out:
            try:
                s.sendall(out)
            except OSError:
                pass
        if done:
            break
    else:
        a.timeout = True
    a.elapsed = time.time() - t0
    s.close()
    return a


def grpc_headers(token=None, ctype="application/grpc", more=None, header="authorization"):
    h = [("content-type", ctype), ("te", "trailers")] if ctype is not None else [("te", "trailers")]
    if token:
        h.append((header, f"Bearer {token}" if header == "authorization" else token))
    return h + (more or [])


def healthy(addr):
    a = request(addr, path="/grpc.health.v1.Health/Check", headers=grpc_headers(), body=frame(b""), bound=5)
    # The gateway has no health service (yet): any gRPC answer within the bound is life there.
    return not a.timeout and a.grpc_status() in (0, 12)


def main():
    coord, learner, gateway, token, learner_token, actor_token = sys.argv[1:7]
    C = "/metahrl.v1.Coordinator/"
    L = "/metahrl.v1.Learner/RunUnit"
    G = "/metahrl.v1.ActorGateway/"
    R = "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"
    Ra = "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo"
    H = "/grpc.health.v1.Health/Check"
    ct = grpc_headers(token)
    garbage = bytes(range(256)) * 4
    bad_wire = b"\x0f\x01"  # field 1, wire type 7
    bad_utf8 = ld(1, b"\xff\xfe\xfd")  # GetJob.job_id, not UTF-8
    huge = frame(b"abc", length=0xFFFFFFFF)
    cases = []

    def case(name, addr, path, want, **kw):
        cases.append((name, addr, path, want, kw))

    # want: "refuse" (any non-OK gRPC status or HTTP 4xx/5xx other than 500), or a tuple of
    # acceptable (http, grpc) pairs where None matches anything.
    for port_name, addr, path, hdr in (("coord", coord, C + "GetJob", ct), ("learner", learner, L, grpc_headers(learner_token)),
                                      ("gateway", gateway, G + "PullTask", grpc_headers(actor_token, header="x-metahrl-token"))):
        case(f"{port_name}: truncated frame (len 100, 3 sent)", addr, path, "refuse", headers=hdr,
             body=frame(b"abc", length=100))
        case(f"{port_name}: frame header cut at 3 bytes", addr, path, "refuse", headers=hdr, body=b"\x00\x00\x00")
        case(f"{port_name}: length shorter than payload (two messages)", addr, path, "refuse", headers=hdr,
             body=frame(b"\x0a\x01a\x0a\x01b", length=3))
        case(f"{port_name}: garbage protobuf", addr, path, "refuse", headers=hdr, body=frame(garbage))
        case(f"{port_name}: wire type 7", addr, path, "refuse", headers=hdr, body=frame(bad_wire))
        case(f"{port_name}: huge length prefix, ended", addr, path, "refuse", headers=hdr, body=huge)
        case(f"{port_name}: huge length prefix, stalled", addr, path, "refuse", headers=hdr, body=huge, end=False)
        # The gRPC spec: a compressed flag without grpc-encoding MUST be Internal.
        case(f"{port_name}: compressed flag, no grpc-encoding", addr, path, ((200, 13),), headers=hdr,
             body=frame(b"\x0a\x01a", flag=1))
        case(f"{port_name}: compressed flag, gzip of garbage", addr, path, "refuse",
             headers=hdr + [("grpc-encoding", "gzip")], body=frame(garbage, flag=1))
        case(f"{port_name}: flag byte 7", addr, path, "refuse", headers=hdr, body=frame(b"", flag=7))
        case(f"{port_name}: content-type application/json", addr, path, ((415, None),),
             headers=grpc_headers(None, "application/json"), body=b"{}")
        case(f"{port_name}: no content-type", addr, path, ((415, None),), headers=grpc_headers(None, None),
             body=frame(b""))
        case(f"{port_name}: GET", addr, path, ((405, None),), method="GET", headers=[])
        case(f"{port_name}: PUT with a gRPC body", addr, path, ((405, None),), method="PUT", headers=hdr,
             body=frame(b""))
        case(f"{port_name}: health check garbage", addr, H, "refuse", headers=grpc_headers(), body=frame(garbage))
    # The coordinator's own.
    case("coord: empty body (no message)", coord, C + "GetJob", "refuse", headers=ct, body=b"")
    case("coord: GetJob job_id not UTF-8", coord, C + "GetJob", "refuse", headers=ct, body=frame(bad_utf8))
    case("coord: SubmitJob empty request", coord, C + "SubmitJob", "refuse", headers=ct, body=frame(b""))
    case("coord: SubmitJob 5 MiB body", coord, C + "SubmitJob", "refuse", headers=ct,
         body=frame(ld(1, b"x" * (5 << 20))))
    case("coord: ListJobs page_token garbage", coord, C + "ListJobs", "refuse", headers=ct,
         body=frame(ld(2, b"\x00not-a-token")))
    case("coord: ListJobs page_size 2^31", coord, C + "ListJobs", ((200, 0), (200, 3), (200, 11)), headers=ct,
         body=frame(b"\x08" + varint(2**31 - 1)))
    case("coord: WatchJob garbage", coord, C + "WatchJob", "refuse", headers=ct, body=frame(garbage))
    case("coord: CancelJob no such job", coord, C + "CancelJob", "refuse", headers=ct, body=frame(ld(1, b"nope")))
    case("coord: unknown method", coord, C + "Nope", "refuse", headers=ct, body=frame(b""))
    case("coord: unknown service", coord, "/no.Such/Call", "refuse", headers=ct, body=frame(b""))
    case("coord: path without a slash", coord, "GetJob", "refuse", headers=ct, body=frame(b""))
    case("coord: reflection v1 garbage", coord, R, "refuse", headers=grpc_headers(), body=frame(garbage))
    case("coord: reflection v1alpha garbage", coord, Ra, "refuse", headers=grpc_headers(), body=frame(garbage))
    case("coord: reflection v1 truncated", coord, R, "refuse", headers=grpc_headers(), body=frame(b"ab", length=50))
    case("coord: reflection v1 compressed flag", coord, R, ((200, 13),), headers=grpc_headers(),
         body=frame(b"\x3a\x00", flag=1))
    case("coord: grpc-timeout garbage", coord, C + "ListJobs", "any", headers=ct + [("grpc-timeout", "9999999999Z")],
         body=frame(b""))
    # A header value with control characters is malformed HTTP/2: h2 ends the connection with
    # PROTOCOL_ERROR, a refusal (checked: the server is healthy after it).
    case("coord: authorization garbage", coord, C + "ListJobs", "refuse_or_goaway",
         headers=grpc_headers(None, more=[("authorization", "Bearer \x01\x02" + "x" * 2000)]), body=frame(b""))
    case("coord: content-type application/grpc-web", coord, C + "ListJobs", ((415, None),),
         headers=grpc_headers(token, "application/grpc-web"), body=frame(b""))
    case("coord: DELETE", coord, C + "ListJobs", ((405, None),), method="DELETE", headers=ct, body=frame(b""))
    case("coord: HEAD", coord, C + "ListJobs", ((405, None),), method="HEAD", headers=ct)

    def rst_midway(conn, sid, s):
        conn.send_data(sid, frame(b"\x0a\x01", length=40)[:6])
        conn.reset_stream(sid)
        s.sendall(conn.data_to_send())

    # The client reset its own stream: no answer is owed, only the server's health after it.
    case("coord: RST_STREAM mid-body", coord, C + "SubmitJob", "reset", headers=ct, end=False, extra=rst_midway,
         bound=3)
    case("gateway: PushChunks truncated stream", gateway, G + "PushChunks", "refuse",
         headers=grpc_headers(actor_token, header="x-metahrl-token"), body=frame(b"\x08\x01") + frame(b"ab", length=9))

    results = []
    findings = 0
    for name, addr, path, want, kw in cases:
        try:
            a = request(addr, path=path, **kw)
        except Exception as e:
            a = Answer()
            a.goaway = f"client error {e!r}"
        gs = a.grpc_status()
        if want == "reset":
            ok = True
        elif a.timeout:
            ok = False
        elif want == "any":
            ok = True
        elif want == "refuse_or_goaway" and a.goaway is not None:
            ok = True
        elif want in ("refuse", "refuse_or_goaway"):
            refused_http = a.status is not None and a.status >= 400 and a.status != 500
            ok = (gs not in (None, 0, 13)) or refused_http or (a.reset is not None and gs is None)
        else:
            ok = any((w_http is None or a.status == w_http) and (w_gs is None or gs == w_gs) for w_http, w_gs in want)
        up = healthy(addr)
        verdict = "pass" if ok and up else "FINDING"
        findings += verdict != "pass"
        results.append({"case": name, "path": path, "answer": a.summary(), "healthy_after": up, "verdict": verdict})
        print(f"{verdict:8} {name}: {a.summary()}{'' if up else ' (NOT HEALTHY AFTER)'}", flush=True)
    print(f"{len(cases)} cases, {findings} findings")
    if len(sys.argv) > 7:
        with open(sys.argv[7], "w") as f:
            json.dump(results, f, indent=1)
    sys.exit(1 if findings else 0)


if __name__ == "__main__":
    main()
