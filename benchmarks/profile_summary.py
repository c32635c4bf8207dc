"""Summarise a py-spy raw profile: ``python -m benchmarks.profile_summary PROFILE.txt [--top 40]``.

Record one of a running training job (py-spy is a diagnostic, not a dependency: ``pip install
py-spy``), e.g. ``py-spy record --pid PID --duration 60 --rate 50 --nonblocking --format raw -o
prof.txt``; this prints, for each function, the share of samples in which it is on the stack
(inclusive time), then the share of the leaf frames (where the time is spent itself).
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path


def summarise(path: Path):
    total, inclusive, leaf = 0, collections.Counter(), collections.Counter()
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        total += n
        frames = [f.split(" (")[0] for f in stack.split(";")]
        for name in set(frames):
            inclusive[name] += n
        leaf[stack.split(";")[-1]] += n
    if not total:
        raise ValueError(f"{path}: no samples (expected py-spy --format raw lines 'frame;frame;... count')")
    return total, inclusive, leaf


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("profile", type=Path)
    parser.add_argument("--top", type=int, default=40)
    args = parser.parse_args(argv)
    try:
        total, inclusive, leaf = summarise(args.profile)
    except (OSError, ValueError) as e:
        parser.error(str(e))
    print(f"{total} samples; inclusive share per function:")
    for name, n in inclusive.most_common(args.top):
        print(f"  {n / total:6.1%}  {name}")
    print("leaf frames (self time):")
    for name, n in leaf.most_common(args.top // 2):
        print(f"  {n / total:6.1%}  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
