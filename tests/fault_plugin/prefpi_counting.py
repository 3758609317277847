"""Test plugin for the fault matrix: ``--preference.type=counting_file``, a FileSource that logs every
ranking it hands to the driver, and flags one handed out although the iteration's ranking.json
already existed (the driver asking again for a ranking it has)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from lerobot_prefpi.steering.preferences import FilePreference, FileSource, PreferenceConfig


class CountingFileSource(FileSource):
    def rank(self, iteration, rollouts, iteration_dir):
        ranking = super().rank(iteration, rollouts, iteration_dir)
        log = Path(self.path.format(iteration=iteration, iteration_dir=iteration_dir)).parent / "served.jsonl"
        with open(log, "a") as f:
            f.write(json.dumps({"iteration": iteration,
                                "ranking_json_existed": (Path(iteration_dir) / "ranking.json").is_file()}) + "\n")
        return ranking


@PreferenceConfig.register_subclass("counting_file")
@dataclass
class CountingFilePreference(FilePreference):
    def build(self):
        return CountingFileSource(self.path, self.wait_s, poll_s=0.2)
