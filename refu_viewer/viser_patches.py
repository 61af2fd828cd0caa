"""Viser 1.1.1 behaviour the viewer corrects from outside (no hook exists for it in Viser's API).

Upload acknowledgements: Viser broadcasts each ``FileTransferPartAck`` of an upload to every browser and
keeps it in the persistent broadcast buffer. Browsers other than the uploader (and every browser that
connects later, replaying the buffer) then get an ack for an upload they never started and show it as a
stuck "Uploading undefined" notification; the buffer also grows by one message per uploaded part.
:func:`route_upload_acks` sends each ack to the uploading browser alone, on its own connection (not
buffered for replay).
"""

from __future__ import annotations

from typing import Any

from viser._messages import FileTransferPartAck


class _AcksToUploader:
    """Stands in for the server-wide message interface of ``server.gui``: an upload's acks go to the
    browser uploading it, everything else to ``inner`` unchanged."""

    def __init__(self, inner: Any, server: Any) -> None:
        self._inner = inner
        self._server = server

    def queue_message(self, message: Any) -> None:
        if not isinstance(message, FileTransferPartAck):
            self._inner.queue_message(message)
            return
        state = self._server.gui._current_file_upload_states.get(message.transfer_uuid)
        client = None if state is None else self._server.get_clients().get(state["client_id"])
        if client is not None:  # else the uploader has gone: nobody is waiting for the ack
            client._websock_connection.queue_message(message)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def route_upload_acks(server: Any) -> None:
    """Send upload acknowledgements of ``server.gui``'s upload buttons to the uploading browser only."""
    gui = server.gui
    if not isinstance(gui._websock_interface, _AcksToUploader):
        gui._websock_interface = _AcksToUploader(gui._websock_interface, server)


def buffered_upload_acks(server: Any) -> int:
    """How many upload acks the broadcast buffer holds (replayed to every new browser): 0 once routed."""
    buffer = server._websock_server._broadcast_buffer
    with buffer.buffer_lock:
        return sum(isinstance(m, FileTransferPartAck) for m in buffer.message_from_id.values())
