"""Network lab, the adapters of :mod:`app.net` (docs/delay.md): :mod:`.impairment` (asyncio TCP proxy),
:mod:`.netns` (kernel network namespaces), :mod:`.dashboard` (FastAPI routes + the DelayMonitor component),
:mod:`.experiment` and :mod:`.cli` (``telecath experiment transmission``, ``telecath link``),
:mod:`.fake_site` (a stand-in site for previews and tests).
"""
