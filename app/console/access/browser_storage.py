"""Asking a browser for what it keeps in its local storage, without a thread waiting for
the answer (viser's ``local_storage.get_item`` blocks its caller until the browser
answers; a socket that never answers would hold that thread)."""

from __future__ import annotations

import secrets
from collections.abc import Callable
from concurrent.futures import Executor
from typing import Any

import viser


def ask_local_storage(
    client: viser.ClientHandle,
    key: str,
    pool: Executor,
    answered: Callable[[viser.ClientHandle, str], object],
) -> None:
    """Ask ``client``'s browser for its local-storage ``key``; ``answered(client,
    value)`` runs on ``pool`` when a non-empty value comes back. Nothing runs if the
    browser has none, never answers, or the pool is shut down (the console stops)."""
    from viser import _messages

    request_uuid = secrets.token_hex(16)
    connection = client._websock_connection  # pyright: ignore[reportPrivateUsage]
    message_type = _messages.LocalStorageGetItemResponseMessage

    def on_message(_client_id: int, message: Any) -> None:
        if message.request_uuid != request_uuid:
            return
        connection.unregister_handler(message_type, on_message)
        if message.error is None and message.value:
            try:
                pool.submit(answered, client, str(message.value))
            except RuntimeError:  # the pool is shut down: the console is stopping
                pass

    connection.register_handler(message_type, on_message)
    connection.queue_message(
        _messages.LocalStorageGetItemRequestMessage(key=key, request_uuid=request_uuid)
    )
    client.flush()
