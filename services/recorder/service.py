"""recorder on the bus: everything under opal/<ns>/** into MCAP files in <run_dir>."""
from __future__ import annotations

import json

from services.recorder.mcap_log import McapLog
from services.runtime.service import RAW, Service


class RecorderService(Service):
    name = "recorder"

    def setup(self) -> None:
        self.log = McapLog(self.settings.run_dir, max_bytes=int(self.settings.log_max_mb * 1024 * 1024),
                           max_duration_s=self.settings.log_max_s,
                           metadata={"ns": self.ns, "settings": json.dumps(self.settings.to_argv())})
        self.on("**", RAW, self._record)

    def _record(self, payload: bytes, key: str) -> None:
        self.log.write(key, payload)
        self.log.tick()

    def idle(self) -> None:
        self.log.tick()

    def health(self) -> dict:
        return {**super().health(), "log_file": str(self.log.current.resolve()) if self.log.current else None,
                "recorded": self.log.messages}

    def teardown(self) -> None:
        self.log.close()
