#!/usr/bin/env python3
"""Runs a command under `nice -n 15` and prints its wall time and, per thread (by name, e.g.
`actor-flow0`), CPU time and run-queue wait from /proc/PID/task/*/schedstat (Linux), sampled every
0.2 s until it exits. CPU time is what a thread burnt; the in-call times of `summary.json` are wall
time inside steps, which includes preemption.

    python3 tools/thread_cpu.py target/release/hislam run --quiet --out OUT DATA
"""
import os
import subprocess
import sys
import time


def main() -> None:
    p = subprocess.Popen(["nice", "-n", "15"] + sys.argv[1:])
    last = {}
    t0 = time.time()
    while p.poll() is None:
        try:
            tids = os.listdir(f"/proc/{p.pid}/task")
        except FileNotFoundError:
            break
        for t in tids:
            try:
                stat = open(f"/proc/{p.pid}/task/{t}/stat").read()
                name = stat[stat.index("(") + 1 : stat.rindex(")")]
                a = open(f"/proc/{p.pid}/task/{t}/schedstat").read().split()
                last[name] = (int(a[0]) / 1e9, int(a[1]) / 1e9, int(a[2]))
            except OSError:
                pass
        time.sleep(0.2)
    p.wait()
    print(f"wall {time.time() - t0:.1f}")
    tot = [0.0, 0.0]
    for k, v in sorted(last.items(), key=lambda kv: -kv[1][0]):
        print(f"{k:18s} cpu {v[0]:7.2f} s  runq-wait {v[1]:7.2f} s  slices {v[2]}")
        tot[0] += v[0]
        tot[1] += v[1]
    print(f"total cpu {tot[0]:.2f} s, run-queue wait {tot[1]:.2f} s")
    sys.exit(p.returncode)


if __name__ == "__main__":
    main()
