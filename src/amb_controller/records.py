"""Pre-fault buffer and event log of the controller node (files; no rclpy).

The buffer keeps the last ``seconds`` of samples in a ring (preallocated, no per-sample
allocation); on a fault ``dump`` takes a copy and writes it, oldest first, as CSV with a header,
in a background thread, in chunks that let the control loop have the interpreter between them:
a fault landing must not wait for a file (formatting 2 s of samples takes tens of ms). The event
log appends one JSON object per line (levitate, land, fault, reset, parameter changes, ...).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np


class FaultRecorder:
    """Ring buffer of per-sample rows plus an append-only event log in ``directory``.

    Parameters
    ----------
    directory : where ``events.jsonl`` and ``fault_<n>_<seq>.csv`` go (created on first write)
    sample_time_s : T_S (s); ``seconds / sample_time_s`` rows are kept
    columns : names of the row values, in order
    """

    def __init__(self, directory, sample_time_s: float, seconds: float, columns: tuple[str, ...]):
        self.directory = Path(directory)
        self.columns = tuple(columns)
        self._rows = np.full((max(1, int(round(seconds / sample_time_s))), len(columns)), np.nan)
        self._n = 0
        self.dumps = 0
        self._lock = threading.Lock()
        self._writers: list[threading.Thread] = []

    def append(self, row: np.ndarray) -> None:
        self._rows[self._n % self._rows.shape[0]] = row
        self._n += 1

    def rows(self) -> np.ndarray:
        """The buffered rows, oldest first."""
        size = self._rows.shape[0]
        if self._n <= size:
            return self._rows[:self._n].copy()
        start = self._n % size
        return np.concatenate((self._rows[start:], self._rows[:start]))

    def event(self, text: str, **fields) -> None:
        record = {"wall_time": time.time(), "event": text, **fields}
        with self._lock:
            self.directory.mkdir(parents=True, exist_ok=True)
            with open(self.directory / "events.jsonl", "a", encoding="utf-8") as log:
                log.write(json.dumps(record) + "\n")

    def dump(self, reason: str, seq: int) -> Path:
        """Write the pre-fault buffer (in the background); returns the file's path."""
        self.dumps += 1
        path = self.directory / f"fault_{self.dumps:03d}_seq{seq}.csv"
        header = f"# fault: {reason}\n# " + ",".join(self.columns) + "\n"
        rows = self.rows()
        writer = threading.Thread(target=self._write, args=(path, header, rows, reason, seq),
                                  name=f"pre-fault buffer {self.dumps}", daemon=True)
        self._writers = [w for w in self._writers if w.is_alive()] + [writer]
        writer.start()
        return path

    def _write(self, path: Path, header: str, rows: np.ndarray, reason: str, seq: int,
               chunk: int = 100) -> None:
        with self._lock:
            self.directory.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(".csv.part")
        with open(partial, "w", encoding="utf-8") as out:
            out.write(header)
            for start in range(0, len(rows), chunk):
                np.savetxt(out, rows[start:start + chunk], delimiter=",", fmt="%.9g")
                time.sleep(0.0005)  # hand the interpreter back to the control loop
        partial.replace(path)     # whole or not there: a reader never sees half a file
        self.event("pre-fault buffer written", file=str(path), reason=reason, seq=seq)

    def flush(self, timeout_s: float = 10.0) -> None:
        """Wait for the pre-fault buffers still being written (shutdown, tests)."""
        for writer in self._writers:
            writer.join(timeout_s)
