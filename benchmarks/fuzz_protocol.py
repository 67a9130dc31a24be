"""Long protocol fuzz: random and mutated datagrams against a relay and two streaming clients.

For each group kind (``plain``, and ``secret`` with ``--group-secret``), in one process: a relay
(``RelayThread``, engine auto), two ``NetworkClient`` s writing into their own shared memory and
streaming frames at 30 fps, and fuzzers sending ``--count`` random and ``--count`` mutated
datagrams (mutations of real TRANSFER / ALIVE / DELETE / LOGOUT / REGIST / LOGIN datagrams, the
members' proofs included) to the relay's data and login ports and to the clients. They come
from another port of the same host, from 127.0.0.2, and, where raw sockets are allowed (root),
forged with the members' own address and port and the relay's address (to the clients).

Afterwards: both members must see each other again (fresh frames within 10 s), the process's
RSS is printed before and after (memory flat), and every channel in use in both clients' shared
memory is read back (``rinions.shm.segments.SegmentSet``): non-finite values and non-unit
quaternions are counted. Exit status 1 when a check fails.

Usage: python benchmarks/fuzz_protocol.py [--count 1000000] [--kinds plain,secret] [--seed 1]
"""

from __future__ import annotations

import argparse
import os
import random
import socket
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rinions.formats import Flag  # noqa: E402
from rinions.frame import PoseFrame  # noqa: E402
from rinions.net import codec as protocol  # noqa: E402
from rinions.net.client.network_client import ClientConfig, NetworkClient  # noqa: E402
from rinions.net.group_auth import GroupKeys  # noqa: E402
from rinions.net.netem.forge import ForgedSource  # noqa: E402
from rinions.net.relay.config import RelayConfig  # noqa: E402
from rinions.relay import RelayThread  # noqa: E402
from rinions.shm.segments import SegmentSet  # noqa: E402

HOST = "127.0.0.1"
SECRET = "fuzz_protocol group secret"
GROUP = "FUZZ"
RATE = 40000  #: datagrams per second the fuzzers aim at (the machine is shared)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def pose(seed: float) -> PoseFrame:
    f = PoseFrame()
    idx = np.arange(0, 20)
    rot = np.stack([np.full(20, np.sin(seed)), idx * 0.01, np.full(20, 0.1), np.ones(20)], 1)
    f.rotations[idx] = rot / np.linalg.norm(rot, axis=1, keepdims=True)
    f.positions[0] = (0.1 * np.cos(seed), 1.0, 0.0)
    f.flags[idx] = Flag.ROTATION | Flag.TRACKING | Flag.AVATAR_TRAILER
    f.flags[0] |= Flag.POSITION
    return f


class Members:
    """The relay and two clients of one kind, streaming to each other."""

    def __init__(self, kind: str, base_port: int) -> None:
        self.kind = kind
        self.secret = SECRET if kind == "secret" else None
        config = RelayConfig(min_data_port=base_port, max_data_port=base_port + 9)
        self.relay = RelayThread(HOST, 0, config=config).start()
        self.seen = [Counter(), Counter()]
        self.shms, self.clients, self.uuids = [], [], []
        for i in range(2):
            uuid = f"{i + 1:08x}-f022-4000-8000-{os.getpid():012x}"
            shm = SegmentSet(f"fuzz{os.getpid()}{kind}{i}_")
            cfg = ClientConfig(host=HOST, port=self.relay.login_port, group=GROUP, uuid=uuid,
                               client_port=0, keepalive=5.0, group_secret=self.secret)  # fmt: skip
            client = NetworkClient(cfg, shm, on_frame=self._observer(i))
            client.start()
            self.shms.append(shm)
            self.clients.append(client)
            self.uuids.append(uuid)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._stream, daemon=True)
        self._thread.start()

    def _observer(self, i: int):
        def observe(uuid: str, channel: int, msec: int, frame: PoseFrame) -> None:
            if uuid in self.uuids:  # fuzzed UUIDs are not counted (this dict stays small)
                self.seen[i][uuid] += 1

        return observe

    def _stream(self) -> None:
        t = 0.0
        while not self._stop.wait(1 / 30):
            t += 1 / 30
            for c in self.clients:
                c.send_frame(pose(t))

    def see_each_other(self, timeout: float) -> float | None:
        """Seconds until each has a fresh frame of the other, or None."""
        start = time.monotonic()
        before = [self.seen[0][self.uuids[1]], self.seen[1][self.uuids[0]]]
        while time.monotonic() - start < timeout:
            now = [self.seen[0][self.uuids[1]], self.seen[1][self.uuids[0]]]
            if now[0] > before[0] and now[1] > before[1]:
                return time.monotonic() - start
            time.sleep(0.02)
        return None

    def seeds(self) -> list[bytes]:
        """Real datagrams of this group to mutate (the members' proofs among them)."""
        out = [protocol.login(GROUP)]
        for client, uuid in zip(self.clients, self.uuids):
            s = client.session
            assert s is not None
            key, nat = s.key, s.nat_port
            msgs = [protocol.encode_transfer(key, uuid, nat, 123, pose(0.3)),
                    protocol.alive(key, uuid, nat, 5), protocol.delete(key, uuid, nat),
                    protocol.logout(key, uuid, nat), protocol.regist(key, uuid)]  # fmt: skip
            if self.secret is not None:  # proofs as captured: counters long used up
                keys = GroupKeys(self.secret, GROUP)
                old = [keys.seal(msgs[0], counter=1)]
                old += [keys.sign(m, counter=n) for n, m in enumerate(msgs[1:], 2)]
                msgs = [*old, *msgs]
                out.append(protocol.login(GROUP) + keys.login_trailer())
            out += msgs
        return out

    def targets(self) -> tuple[list[tuple[str, int]], list[tuple[str, int]]]:
        """(relay ports, client ports)."""
        s = self.clients[0].session
        assert s is not None
        relay = [s.data_addr, (HOST, self.relay.login_port)]
        clients = [(HOST, c.session.nat_port) for c in self.clients if c.session]
        return relay, clients

    def shm_check(self) -> tuple[int, int, int]:
        """(channels read, non-finite values, non-unit quaternions) over both clients."""
        channels = bad = non_unit = 0
        for shm in self.shms:
            reader = SegmentSet(shm.prefix, writable=False, clear=False)
            try:
                for ch, uuid in enumerate(reader.index_uuids()):
                    if not uuid:
                        continue
                    frame = reader.read_channel(ch)
                    channels += 1
                    bad += int((~np.isfinite(frame.rotations)).sum())
                    bad += int((~np.isfinite(frame.positions)).sum())
                    rot = (frame.flags & Flag.ROTATION) != 0
                    norms = np.linalg.norm(frame.rotations[rot], axis=1)
                    non_unit += int((np.abs(norms - 1.0) > 1e-3).sum())
            finally:
                reader.close()
        return channels, bad, non_unit

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        for c in self.clients:
            c.stop()
        for s in self.shms:
            s.close()
        self.relay.stop()


def mutate(rng: random.Random, seed: bytes) -> bytes:
    data = bytearray(seed)
    for _ in range(rng.randint(1, 6)):
        r = rng.random()
        if r < 0.6 and data:
            data[rng.randrange(len(data))] = rng.randrange(256)
        elif r < 0.8:
            data = data[: rng.randrange(len(data) + 1)]
        else:
            data += rng.randbytes(rng.randint(1, 64))
    return bytes(data)


def fuzz(members: Members, count: int, rng: random.Random, raw: ForgedSource | None) -> Counter:
    relay_ports, client_ports = members.targets()
    seeds = members.seeds()
    relay_addr = relay_ports[0]
    own = [(HOST, c.session.nat_port) for c in members.clients if c.session]
    senders = []
    for host in (HOST, "127.0.0.2"):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((host, 0))
        s.setblocking(False)
        senders.append(s)
    sent: Counter = Counter()
    start = time.monotonic()
    total = 2 * count
    for n in range(total):
        data = rng.randbytes(rng.randint(0, 200)) if n < count else mutate(rng, rng.choice(seeds))
        kind = "random" if n < count else "mutated"
        r = rng.random()
        if raw is not None and r < 0.25:  # forged: a member's own socket -> relay
            raw.send(data, rng.choice(own), rng.choice(relay_ports))
            sent[f"{kind}:forged_member"] += 1
        elif raw is not None and r < 0.35:  # forged: the relay's data port -> a client
            raw.send(data, relay_addr, rng.choice(client_ports))
            sent[f"{kind}:forged_relay"] += 1
        else:
            sock = senders[rng.randrange(2)]
            dst = rng.choice(relay_ports) if r < 0.9 else rng.choice(client_ports)
            try:
                sock.sendto(data, dst)
            except (BlockingIOError, OSError):
                sent["send_failed"] += 1
                continue
            sent[f"{kind}:{'same_host' if sock is senders[0] else '127.0.0.2'}"] += 1
        if n % 2000 == 0:
            ahead = n / RATE - (time.monotonic() - start)
            if ahead > 0:
                time.sleep(ahead)
        if n and n % 200000 == 0:
            print(f"    {n:,} / {total:,} sent", flush=True)
    for s in senders:
        s.close()
    return sent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=1_000_000, help="random and mutated each")
    parser.add_argument("--kinds", default="plain,secret")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    raw = ForgedSource.make()
    if raw is None:
        print("raw sockets not allowed: no forged member/relay sources (run as root for them)")
    failed = False
    for i, kind in enumerate(args.kinds.split(",")):
        members = Members(kind, 28000 + 20 * i + (os.getpid() % 50) * 100 % 2000)
        try:
            assert members.see_each_other(10.0) is not None, "the members never saw each other"
            time.sleep(1.0)
            rss0 = rss_mb()
            t0 = time.monotonic()
            sent = fuzz(members, args.count, rng, raw)
            fuzz_s = time.monotonic() - t0
            again = members.see_each_other(15.0)
            time.sleep(1.0)
            rss1 = rss_mb()
            channels, bad, non_unit = members.shm_check()
            stats = members.relay.stats()
            joins = [c.stats().joins for c in members.clients]
            drops = Counter()
            for c in members.clients:
                drops.update({k: v for k, v in c.stats().drops.items()})
            print(f"[{kind}] {2 * args.count:,} datagrams in {fuzz_s:.1f} s: {dict(sent)}")
            print(f"  relay: in {stats['datagrams_in']:,}, drops {dict(stats['drops'])}")
            print(f"  clients: joins {joins}, drops {dict(drops.most_common(8))}")
            print(f"  see each other after the fuzz: "
                  f"{'no' if again is None else f'yes, in {again:.2f} s'}")  # fmt: skip
            print(f"  RSS {rss0:.1f} MB before, {rss1:.1f} MB after ({rss1 - rss0:+.1f} MB)")
            print(f"  shared memory: {channels} channels in use, {bad} non-finite values, "
                  f"{non_unit} non-unit quaternions")  # fmt: skip
            failed |= again is None or bad > 0 or non_unit > 0 or rss1 - rss0 > 50
        finally:
            members.close()
    print("FAIL" if failed else "OK")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
