"""Shared shape of the per-tag summaries that end a sensor-tag run (``process`` prints them)."""

from typing import Dict, List


class SensorSummary:
    """Counts warning records and hands this protocol's ``sensor`` records to ``add_read``.

    Subclasses set ``PROTOCOL`` and implement ``add_read(record)`` and ``text()``; they end
    ``text()`` with :meth:`warning_lines`.
    """

    PROTOCOL = ""

    def __init__(self):
        self._warnings: Dict[str, int] = {}

    def add(self, record) -> None:
        t = getattr(record, "TYPE", "")
        if t == "warning":
            self._warnings[record.code] = self._warnings.get(record.code, 0) + 1
        elif t == "sensor" and getattr(record, "protocol", "") == self.PROTOCOL:
            self.add_read(record)

    def add_read(self, record) -> None:
        raise NotImplementedError

    def warning_lines(self) -> List[str]:
        return [f"warning {code}: {n}" for code, n in self._warnings.items()]
