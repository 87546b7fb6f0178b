"""The lfd-deburr HTTP/WebSocket service (DESIGN §7)."""
