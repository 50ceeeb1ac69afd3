"""REST and websocket routers (docs/api.md is the contract)."""
