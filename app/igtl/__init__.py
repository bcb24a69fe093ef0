"""OpenIGTLink bridge: telecath's live catheter in 3D Slicer / PLUS, and tracked tools back in (docs/openigtlink.md).

Cores (pure): :mod:`.crc64`, :mod:`.header`, :mod:`.messages`, :mod:`.frames`, :mod:`.handle`.
Adapters: :mod:`.server` (asyncio TCP), :mod:`.bridge` (the operation-site component).
"""
