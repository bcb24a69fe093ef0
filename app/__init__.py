"""telecath: tele-operated catheter training that sends coordinates instead of images.

Cores (pure, no I/O): :mod:`app.protocol`, :mod:`app.vision`, :mod:`app.wiimote`, :mod:`app.sim`,
:mod:`app.igtl`, :mod:`app.net` (its pure parts). Adapters: :mod:`app.surgery_site`, :mod:`app.operation_site`.
"""

__version__ = "0.1.0"
