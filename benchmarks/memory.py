"""Peak memory of the current process, for benchmarks that compare capture lengths.

``peak_rss_mb()`` reads ``VmHWM`` from /proc/self/status. ``resource.getrusage(...).ru_maxrss``
is not usable for a child started by a benchmark: Linux carries the parent's high-water mark
across fork+exec, so a parent that synthesized a long capture makes the child look big.
"""

import resource


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MB (VmHWM; ru_maxrss where /proc is absent)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
