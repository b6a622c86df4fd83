"""A live view of a running session over the Foxglove WebSocket protocol (docs/deploy.md).

``shoal deploy ... live=8765`` (or ``live=HOST:PORT``; ``shoal dry-run --live PORT``) starts
a Foxglove WebSocket server (the ``foxglove-sdk`` package, the ``deploy`` extra), bound to
127.0.0.1 unless a host is given. Open it in Foxglove (``ws://127.0.0.1:8765``). Every record
the session log writes is also published live:

* ``/shoal/<kind>``: the session log's records as JSON messages with the same JSON Schemas
  as its MCAP channels (:data:`shoal.deploy.session_log.MCAP_SCHEMAS`): ``pose``,
  ``frame``, ``decision`` (poses, commands, latency), ``event`` (watchdog states, e-stop,
  stop-all, capture), ...;
* ``/shoal/poses`` (``foxglove.PosesInFrame``, frame ``pool``): the robots' poses of every
  decision, as the 3D panel draws them;
* ``/shoal/pool`` (``foxglove.SceneUpdate``): the pool's walls, sent with every decision so a
  panel opened late still draws them.

Publishing costs nothing while no client is subscribed (the SDK drops messages without a
sink); a failing client never stops the session.
"""

from __future__ import annotations

import math
from typing import Any

from shoal.deploy.session_log import record_schema

DEFAULT_HOST = "127.0.0.1"


def parse_live(spec: str | int) -> tuple[str, int]:
    """``PORT`` or ``HOST:PORT`` -> (host, port); port 0 picks a free one. ValueError naming
    the expected form."""
    text = str(spec)
    host, sep, port = text.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    if not port.isdigit() or not 0 <= int(port) < 65536 or (sep and not host):
        raise ValueError(f"live={spec!r}: expected PORT or HOST:PORT, e.g. 8765 or 127.0.0.1:8765")
    return host.strip("[]"), int(port)


class LiveView:
    """The Foxglove WebSocket server of one session; :meth:`publish` is the session log's
    mirror (``SessionLog(..., mirror=view.publish)``)."""

    def __init__(
        self, host: str = DEFAULT_HOST, port: int = 8765, pool: tuple = (5.0, 4.0)
    ) -> None:
        import foxglove  # noqa: PLC0415 - the deploy extra

        self._fg = foxglove
        try:
            self.server = foxglove.start_server(name="shoal", host=host, port=port)
        except Exception as exc:  # the SDK raises its own error types for a busy port
            raise OSError(f"live view: cannot serve on {host}:{port} ({exc})") from None
        self.host, self.port = host, self.server.port
        self.pool = pool
        self._channels: dict[str, Any] = {}
        from foxglove.channels import PosesInFrameChannel, SceneUpdateChannel  # noqa: PLC0415

        self._poses = PosesInFrameChannel("/shoal/poses")
        self._scene = SceneUpdateChannel("/shoal/pool")

    @property
    def url(self) -> str:
        """Where Foxglove connects."""
        return f"ws://{self.host}:{self.port}"

    def publish(self, kind: str, t: float, record: dict[str, Any], stamp_ns: int) -> None:
        """One session-log record, live; decisions also as poses and the pool."""
        if kind not in self._channels:
            self._channels[kind] = self._fg.Channel(
                f"/shoal/{kind}", schema=record_schema(kind), message_encoding="json"
            )
        self._channels[kind].log(record, log_time=stamp_ns)
        if kind == "decision" and record.get("poses"):
            self._publish_scene(record["poses"], stamp_ns)

    def _publish_scene(self, poses: list[list[float]], stamp_ns: int) -> None:
        from foxglove import messages as m  # noqa: PLC0415

        ts = m.Timestamp(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
        rows = [p for p in poses if p is not None and all(math.isfinite(v) for v in p[:3])]
        self._poses.log(
            m.PosesInFrame(
                timestamp=ts,
                frame_id="pool",
                poses=[
                    m.Pose(
                        position=m.Vector3(x=float(x), y=float(y), z=0.0),
                        orientation=m.Quaternion(
                            x=0.0, y=0.0, z=math.sin(psi / 2), w=math.cos(psi / 2)
                        ),
                    )
                    for x, y, psi in (r[:3] for r in rows)
                ],
            ),
            log_time=stamp_ns,
        )
        hx, hy = self.pool[0] / 2, self.pool[1] / 2
        corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy), (-hx, -hy)]
        walls = m.LinePrimitive(
            type=m.LinePrimitiveLineType.LineStrip,
            thickness=0.03,
            points=[m.Point3(x=x, y=y, z=0.0) for x, y in corners],
            color=m.Color(r=0.2, g=0.4, b=0.8, a=1.0),
        )
        entity = m.SceneEntity(timestamp=ts, frame_id="pool", id="pool", lines=[walls])
        self._scene.log(m.SceneUpdate(entities=[entity]), log_time=stamp_ns)

    def close(self) -> None:
        """Stop the server."""
        self.server.stop()


__all__ = ["DEFAULT_HOST", "LiveView", "parse_live"]
