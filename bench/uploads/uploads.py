#!/usr/bin/env python3
"""Uploads at disk speed (a benchmark, not a test): one tus upload of a random file into
`flyscan serve` over loopback, beside `dd conv=fsync` and `cp` + `sync` of the same bytes to
the same disk in the same run (and `dd oflag=dsync`, a sync per 8 MiB as a durable answer to
each 8 MiB PATCH needs), and the server's peak memory (VmHWM).

Clients: `curl -T` (one PATCH streaming the whole file; C, so the client is not what limits)
and a persistent-connection client here sending 8 MiB PATCHes with `Upload-Checksum: sha256`
as `flyscan submit` does (each PATCH ends inside a part, and waits for its answer, so its bytes
must be on the disk before the next is sent). Its own speed is measured too, against a sink
that discards (`client alone`).

On S3 (`--s3-endpoint`, a moto server) the peer is one `curl -T` PUT of the same bytes to the
same moto: moto keeps objects in its Python process's memory, so the figure says what the
engine's part streaming costs against what that server takes, not a disk speed.

`--binary` may be given more than once (`LABEL=PATH`, e.g. `main=...` and `this=...`): each
upload then runs once per binary, back to back, between the same peers, so that two builds
compare within one run of the disk. The server's CPU seconds (user + system, from
/proc/PID/stat) stand beside its wall time.

Prints a Markdown table for bench/RESULTS.md. Standard library only.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import http.client
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

MIB = 1 << 20
CHUNK = 8 * MIB


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sync_all() -> None:
    """Flushes what earlier steps left dirty, so that no step pays for the one before."""
    subprocess.run(["sync"], check=True)


def timed(cmd: list[str]) -> float:
    sync_all()
    start = time.monotonic()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.monotonic() - start


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (/proc/PID/stat, fields 14 and 15)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def vm_field(pid: int, field: str) -> int:
    """A /proc/PID/status field in bytes (VmHWM: peak resident memory)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    return 0


class Server:
    """One `flyscan serve --workers 0` on a fresh data folder, stopped by its own PID."""

    def __init__(self, binary: str, data: Path, env: dict[str, str]):
        self.binary, self.data, self.env = binary, data, env
        self.port = free_port()
        self.url = f"127.0.0.1:{self.port}"
        data.mkdir(parents=True)
        out = subprocess.run(
            [binary, "token", "create", "--project", "bench", "--role", "uploader",
             "--data", str(data)],
            check=True, capture_output=True, text=True, env=env)
        self.token = out.stdout.strip().split()[-1]
        self.log = open(data.parent / f"{data.name}.log", "w")
        self.proc = subprocess.Popen(
            [binary, "serve", "--workers", "0", "--listen", self.url, "--data", str(data)],
            stdout=self.log, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + 120
        while True:
            try:
                c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=2)
                c.request("GET", "/healthz")
                if c.getresponse().status == 200:
                    break
            except OSError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"the server did not start; see {self.log.name}")
            time.sleep(0.2)
        self.hwm_at_start = vm_field(self.proc.pid, "VmHWM")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.log.close()

    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}", "Tus-Resumable": "1.0.0"}

    def create(self, length: int, sha256: str) -> str:
        meta = ",".join(f"{k} {base64.b64encode(v.encode()).decode()}"
                        for k, v in (("filename", "bench.bin"), ("sha256", sha256)))
        c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
        c.request("POST", "/v1/uploads", headers={
            **self.headers(), "Upload-Length": str(length), "Upload-Metadata": meta})
        r = c.getresponse()
        r.read()
        if r.status != 201:
            raise SystemExit(f"POST /v1/uploads: {r.status}")
        return r.getheader("Location").rstrip("/").rsplit("/", 1)[-1]

    def check_complete(self, upload_id: str, sha256: str) -> None:
        c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
        c.request("GET", f"/v1/uploads/{upload_id}", headers=self.headers())
        r = c.getresponse()
        body = r.read().decode()
        if r.status != 200 or '"complete":true' not in body.replace(" ", "") or sha256 not in body:
            raise SystemExit(f"the upload did not complete with the file's SHA-256: {body}")


def upload_curl(server: Server, src: Path, length: int, sha256: str) -> float:
    sync_all()
    start = time.monotonic()
    upload_id = server.create(length, sha256)
    h = [a for k, v in {**server.headers(), "Upload-Offset": "0",
                         "Content-Type": "application/offset+octet-stream"}.items()
         for a in ("-H", f"{k}: {v}")]
    out = subprocess.run(
        ["curl", "-sS", "-o", "/dev/null", "-w", "%{http_code}", "-X", "PATCH", "-T", str(src),
         *h, f"http://{server.url}/v1/uploads/{upload_id}"],
        check=True, capture_output=True, text=True)
    elapsed = time.monotonic() - start
    if out.stdout.strip() != "204":
        raise SystemExit(f"PATCH answered {out.stdout}")
    server.check_complete(upload_id, sha256)
    return elapsed


def chunk_checksum(chunk: bytes) -> str:
    """The tus checksum header `flyscan submit` sends with each PATCH."""
    return "sha256 " + base64.b64encode(hashlib.sha256(chunk).digest()).decode()


def send_chunks(host: str, port: int, src: Path, length: int, path_of, headers_of) -> None:
    """8 MiB PATCHes on one connection, each with its SHA-256 and waiting for its answer (as
    `flyscan submit` does)."""
    c = http.client.HTTPConnection(host, port, timeout=600, blocksize=MIB)
    offset = 0
    with open(src, "rb") as f:
        while offset < length:
            chunk = f.read(CHUNK)
            c.request("PATCH", path_of(), body=chunk, headers=headers_of(offset, chunk))
            r = c.getresponse()
            r.read()
            if r.status not in (200, 204):
                raise SystemExit(f"PATCH at {offset}: {r.status}")
            offset += len(chunk)


def upload_chunked(server: Server, src: Path, length: int, sha256: str) -> float:
    sync_all()
    start = time.monotonic()
    upload_id = server.create(length, sha256)
    send_chunks("127.0.0.1", server.port, src, length, lambda: f"/v1/uploads/{upload_id}",
                lambda offset, chunk: {**server.headers(), "Upload-Offset": str(offset),
                                       "Content-Type": "application/offset+octet-stream",
                                       "Content-Length": str(len(chunk)),
                                       "Upload-Checksum": chunk_checksum(chunk)})
    elapsed = time.monotonic() - start
    server.check_complete(upload_id, sha256)
    return elapsed


def chunked_client_alone(src: Path, length: int) -> float:
    """The chunked client against a sink that reads each body and answers 204 at once."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    port = listener.getsockname()[1]

    def sink() -> None:
        conn, _ = listener.accept()
        buf = bytearray(MIB)
        with conn:
            pending = b""
            while True:
                while b"\r\n\r\n" not in pending:
                    more = conn.recv(65536)
                    if not more:
                        return
                    pending += more
                head, pending = pending.split(b"\r\n\r\n", 1)
                n = next(int(line.split(b":")[1]) for line in head.split(b"\r\n")
                         if line.lower().startswith(b"content-length:"))
                n -= len(pending)
                pending = b""
                view = memoryview(buf)
                while n > 0:
                    got = conn.recv_into(view, min(n, len(buf)))
                    if not got:
                        return
                    n -= got
                conn.sendall(b"HTTP/1.1 204 No Content\r\n\r\n")

    t = threading.Thread(target=sink, daemon=True)
    t.start()
    start = time.monotonic()
    send_chunks("127.0.0.1", port, src, length, lambda: "/",
                lambda offset, chunk: {"Content-Length": str(len(chunk)),
                                       "Upload-Checksum": chunk_checksum(chunk)})
    elapsed = time.monotonic() - start
    listener.close()
    return elapsed


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(CHUNK):
            h.update(block)
    return h.hexdigest()


def mbps(length: int, seconds: float) -> float:
    return length / seconds / 1e6


def labelled(binaries: list[str]) -> list[tuple[str, str]]:
    """`LABEL=PATH` or `PATH` (labelled by its position when there are several)."""
    out = []
    for i, b in enumerate(binaries):
        label, sep, path = b.partition("=")
        out.append((label, path) if sep else ("" if len(binaries) == 1 else f"#{i + 1}", b))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--binary", required=True, action="append",
                   help="flyscan to measure, PATH or LABEL=PATH; repeat to compare builds")
    p.add_argument("--mib", type=int, default=2048, help="size of the file (MiB)")
    p.add_argument("--work", default=None, help="folder on the disk to measure (a temp one in it)")
    p.add_argument("--s3-endpoint", default=None, help="a moto server: also measure S3")
    p.add_argument("--s3-mib", type=int, default=512, help="size of the S3 file (moto keeps it in memory)")
    p.add_argument("--s3-bucket", default="flyscan-test")
    args = p.parse_args()
    binaries = labelled(args.binary)
    named = lambda label, what: f"{what} [{label}]" if label else what
    clients = (("curl -T, one PATCH", upload_curl),
               ("8 MiB PATCHes + sha256 (as flyscan submit)", upload_chunked))

    def measure(store: str, env: dict[str, str], src: Path, length: int, sha: str,
                rows: list) -> None:
        """Each client against each binary, back to back."""
        for name, run in clients:
            for label, binary in binaries:
                server = Server(binary, work / f"srv{store}{len(rows)}", env)
                try:
                    t = run(server, src, length, sha)
                    hwm = vm_field(server.proc.pid, "VmHWM")
                    cpu = cpu_seconds(server.proc.pid)
                    rows.append((store, named(label, name), t, cpu, hwm))
                    print(f"{store} {named(label, name)}: {t:.2f} s, server {cpu:.2f} CPU s; "
                          f"VmHWM {server.hwm_at_start / MIB:.0f} MiB at start, "
                          f"{hwm / MIB:.0f} MiB after", flush=True)
                finally:
                    server.stop()
                    shutil.rmtree(server.data, ignore_errors=True)

    work = Path(tempfile.mkdtemp(prefix="flyscan-uploads-", dir=args.work))
    rows: list[tuple[str, str, float, float | None, int | None]] = []
    try:
        length = args.mib * MIB
        src = work / "src.bin"
        with open(src, "wb") as f:
            for _ in range(args.mib // 8):
                f.write(os.urandom(CHUNK))
            f.write(os.urandom(length % CHUNK))
        sha256 = file_sha256(src)
        print(f"file: {length} bytes ({args.mib} MiB) in {work}", flush=True)

        dd = lambda: timed(["dd", f"if={src}", f"of={work / 'dd.bin'}", "bs=8M", "conv=fsync"])
        cp = lambda: timed(["sh", "-c", f"cp {src} {work / 'cp.bin'} && sync {work / 'cp.bin'}"])
        env = dict(os.environ)
        # Before and after the uploads: the disk's speed drifts with what else runs.
        peers = [dd()]
        (work / "dd.bin").unlink()
        rows.append(("peer", "dd bs=8M conv=fsync", peers[0], None, None))
        t = cp()
        (work / "cp.bin").unlink()
        rows.append(("peer", "cp + sync", t, None, None))
        # What the disk itself gives when every 8 MiB must be on it before the next is sent,
        # as a durable answer to each 8 MiB PATCH needs (the floor of that client, not dd's).
        t = timed(["dd", f"if={src}", f"of={work / 'dsync.bin'}", "bs=8M", "oflag=dsync"])
        (work / "dsync.bin").unlink()
        rows.append(("peer", "dd bs=8M oflag=dsync (a sync per 8 MiB)", t, None, None))
        t = chunked_client_alone(src, length)
        rows.append(("client alone", "8 MiB PATCHes into a sink", t, None, None))
        measure("local", env, src, length, sha256, rows)
        peers.append(dd())
        (work / "dd.bin").unlink()
        rows.append(("peer", "dd bs=8M conv=fsync (again)", peers[1], None, None))
        disk = mbps(length, sum(peers) / len(peers))

        print(f"\n| store | what | s | server CPU s | MB/s | ratio to dd (mean of the two) | server VmHWM MiB |")
        print("|---|---|---|---|---|---|---|")
        for store, what, t, cpu, hwm in rows:
            ratio = mbps(length, t) / disk
            mem = f"{hwm / MIB:.0f}" if hwm else ""
            cpu_s = f"{cpu:.2f}" if cpu is not None else ""
            print(f"| {store} | {what} | {t:.2f} | {cpu_s} | {mbps(length, t):.0f} | {ratio:.2f} | {mem} |")
        print(f"\ndd's two runs: {peers[0]:.2f} s and {peers[1]:.2f} s "
              f"({max(peers) / min(peers):.2f}x apart)")

        if args.s3_endpoint:
            s3_rows: list = []
            s3_len = args.s3_mib * MIB
            s3_src = work / "s3.bin"
            with open(src, "rb") as f, open(s3_src, "wb") as out:
                for _ in range(0, s3_len, CHUNK):
                    out.write(f.read(min(CHUNK, s3_len - out.tell())))
            s3_sha = file_sha256(s3_src)
            start = time.monotonic()
            subprocess.run(["curl", "-fsS", "-o", "/dev/null", "-T", str(s3_src),
                            f"{args.s3_endpoint}/{args.s3_bucket}/bench-peer-{os.getpid()}"],
                           check=True)
            s3_rows.append(("peer", "curl -T PUT to moto", time.monotonic() - start, None, None))
            s3_env = {**env, "FLYSCAN_STORE_URL": f"s3://{args.s3_bucket}/bench-{os.getpid()}",
                      "AWS_ENDPOINT": args.s3_endpoint}
            measure("s3 (moto)", s3_env, s3_src, s3_len, s3_sha, s3_rows)
            print(f"\nS3 (moto), {args.s3_mib} MiB:")
            print("| store | what | s | server CPU s | MB/s | ratio to the PUT | ratio to dd | server VmHWM MiB |")
            print("|---|---|---|---|---|---|---|---|")
            put = s3_rows[0][2]
            for store, what, t, cpu, hwm in s3_rows:
                mem = f"{hwm / MIB:.0f}" if hwm else ""
                cpu_s = f"{cpu:.2f}" if cpu is not None else ""
                print(f"| {store} | {what} | {t:.2f} | {cpu_s} | {mbps(s3_len, t):.0f} | {put / t:.2f} | "
                      f"{mbps(s3_len, t) / disk:.2f} | {mem} |")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
