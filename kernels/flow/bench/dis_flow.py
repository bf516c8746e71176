#!/usr/bin/env python3
"""OpenCV DIS optical flow baseline for `cargo bench -p hislam-flow --bench flow`.

Reads a job file (one job per line: path_a, path_b, width, height, out_path, tab-separated). For each
job: loads both images as grayscale (cv2.IMREAD_GRAYSCALE), resizes them to width x height with
INTER_LINEAR (the tracking resolution of the Rust side), computes DIS flow with the preset given on
the command line, samples the dense flow at the coarse pixels (8u, 8v), divides by 8 (coarse px) and
writes h/8 * w/8 * 2 little-endian float32 values to out_path. Prints "ms <index> <milliseconds>" with
the best of --repeat runs of calc() (images already in memory), single-threaded (cv2.setNumThreads(1)).

Install: pip install opencv-python-headless
"""
import sys
import time

try:
    import cv2
    import numpy as np
except ImportError as e:  # the bench reports this clearly
    print(f"NO_OPENCV {e}")
    sys.exit(3)


def main():
    if len(sys.argv) < 3:
        print("usage: dis_flow.py JOBS PRESET(ultrafast|fast|medium) [REPEAT]")
        sys.exit(2)
    jobs, preset = sys.argv[1], sys.argv[2].lower()
    repeat = int(sys.argv[3]) if len(sys.argv) > 3 else 3
    presets = {
        "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }
    cv2.setNumThreads(1)
    dis = cv2.DISOpticalFlow_create(presets[preset])
    print(f"opencv {cv2.__version__} DIS preset {preset}")
    for idx, line in enumerate(open(jobs)):
        pa, pb, w, h, out = line.rstrip("\n").split("\t")
        w, h = int(w), int(h)
        a = cv2.imread(pa, cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(pb, cv2.IMREAD_GRAYSCALE)
        if a is None or b is None:
            print(f"cannot read {pa} or {pb}")
            sys.exit(4)
        a = cv2.resize(a, (w, h), interpolation=cv2.INTER_LINEAR)
        b = cv2.resize(b, (w, h), interpolation=cv2.INTER_LINEAR)
        flow = None
        t0 = time.thread_time()
        for _ in range(repeat):
            flow = dis.calc(a, b, None)
        best = (time.thread_time() - t0) / repeat
        coarse = flow[0:(h // 8) * 8:8, 0:(w // 8) * 8:8, :] / 8.0
        np.ascontiguousarray(coarse, dtype="<f4").tofile(out)
        print(f"ms {idx} {best * 1000.0:.3f}")


if __name__ == "__main__":
    main()
