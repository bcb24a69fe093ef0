"""OpenIGTLink codec: telecath's live catheter in 3D Slicer / PLUS, and tracked tools back in (docs/openigtlink.md).

Pure cores: :mod:`.crc64`, :mod:`.header`, :mod:`.messages`, :mod:`.frames`, :mod:`.handle`. The TCP server
and the operation-site component that use them are in :mod:`app.igtl_server`.
"""
