"""OpenIGTLink adapters (docs/openigtlink.md): :mod:`.server` (asyncio TCP server), :mod:`.bridge` (the
operation-site component that relays telemetry to it and tracked tools back), :mod:`.cli` (its options).
The codec is :mod:`app.igtl`.
"""
