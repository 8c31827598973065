"""Opens a COPC file with laspy (another project's COPC reader, the one QGIS-side Python
tools use) and reports what it finds: the header's point count, the COPC info, and the
points of every level and of the whole octree, each counted once. Exits non-zero when laspy
refuses the file or the counts disagree.

    pip install laspy lazrs
    python bench/copc/check_laspy.py FILE.copc.laz [EXPECTED_POINTS]
"""

import sys
import time

import laspy
import numpy as np


def main() -> int:
    path = sys.argv[1]
    expected = int(sys.argv[2]) if len(sys.argv) > 2 else None
    started = time.perf_counter()
    with laspy.CopcReader.open(path) as reader:
        header = reader.header
        info = reader.copc_info
        everything = reader.query()
        levels = []
        level = 0
        while True:
            points = reader.query(level=level)
            if len(points) == 0:
                break
            levels.append(len(points))
            level += 1
    elapsed = time.perf_counter() - started
    n = header.point_count
    print(f"laspy {laspy.__version__}: CopcReader opened {path}")
    print(f"header: LAS {header.version}, point format {header.point_format.id}, {n} points")
    print(f"COPC info: center {info.center}, halfsize {info.halfsize}, spacing {info.spacing}")
    print(f"query(): {len(everything)} points; per level: {levels} (sum {sum(levels)})")
    print(f"read in {elapsed:.2f} s")
    xyz = np.stack([everything.x, everything.y, everything.z], axis=1)
    unique = len(np.unique(np.asarray(everything.gps_time)))
    print(f"distinct GPS times: {unique}; extent min {xyz.min(axis=0)} max {xyz.max(axis=0)}")
    ok = len(everything) == n and sum(levels) == n
    if expected is not None:
        ok = ok and n == expected
    print("OK" if ok else "MISMATCH")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
