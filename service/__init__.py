"""The lfd-deburr HTTP/WebSocket service (docs/design.md §7)."""
