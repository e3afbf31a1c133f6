"""The progress of `bench run`: a tqdm bar on stderr (episodes done, successes so far, ETA) and/or one JSON
line per finished episode on stdout (`--jsonl`)."""
from __future__ import annotations

import json
from typing import TextIO


class Progress:
    def __init__(self, output: str, total: int, done: int, successes: int, stdout: TextIO, stderr: TextIO):
        from tqdm import tqdm

        self._jsonl = output == "jsonl"
        self._stdout = stdout
        self._successes, self._finished = successes, done
        self._bar = tqdm(total=total, initial=done, desc="episodes", unit="ep", file=stderr,
                         disable=output == "quiet", dynamic_ncols=True)
        self._bar.set_postfix_str(self._postfix())

    def _postfix(self) -> str:
        return f"success {self._successes}/{self._finished}"

    def episode(self, record: dict) -> None:
        self._finished += 1
        self._successes += bool(record["success"])
        if self._jsonl:
            self._stdout.write(json.dumps(record, allow_nan=False) + "\n")
            self._stdout.flush()
        self._bar.set_postfix_str(self._postfix(), refresh=False)
        self._bar.update(1)

    def elsewhere(self, finished: int, successes: int) -> None:
        """Episodes that another process on the same run folder finished meanwhile."""
        self._finished += finished
        self._successes += successes
        self._bar.set_postfix_str(self._postfix(), refresh=False)
        self._bar.update(finished)

    def note(self, text: str) -> None:
        if not self._bar.disable:
            self._bar.write(text, file=self._bar.fp)

    def close(self) -> None:
        self._bar.close()
