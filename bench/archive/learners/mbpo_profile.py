"""Summarises a py-spy raw profile (`py-spy record -f raw`) into inclusive/self shares.

  py-spy record -d 60 -r 50 -p PID -f raw -o /tmp/prof.raw --nonblocking
  python bench/archive/learners/mbpo_profile.py /tmp/prof.raw \
      > bench/archive/learners/mbpo_profile.log
"""
import collections
import sys


def main(path: str, top: int = 45) -> None:
    total, own, incl = 0, collections.Counter(), collections.Counter()
    for line in open(path):
        stack, _, n = line.rstrip().rpartition(" ")
        if not stack:
            continue
        frames = stack.split(";")
        total += int(n)
        own[frames[-1]] += int(n)
        for f in set(frames):
            incl[f] += int(n)
    print(f"{total} samples; inclusive share:")
    for f, n in incl.most_common(top):
        print(f"{n / total:6.1%}  {f}")
    print("self share:")
    for f, n in own.most_common(top // 2):
        print(f"{n / total:6.1%}  {f}")


if __name__ == "__main__":
    main(sys.argv[1])
