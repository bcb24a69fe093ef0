"""Delay: clock sync, the impairment link, delay statistics, image feedback, the dashboard (docs/delay.md).

Pure cores: :mod:`clock`, :mod:`link_settings`, :mod:`presets`, :mod:`shaper`, :mod:`rolling`,
:mod:`delay_stats`, :mod:`metrics`, :mod:`jpeg_feedback`. Adapters: :mod:`impairment` (asyncio TCP proxy),
:mod:`dashboard` (FastAPI routes + the DelayMonitor component), :mod:`experiment` and :mod:`cli`
(``telecath experiment transmission``, ``telecath link``), :mod:`fake_site` (a stand-in site for previews/tests).
"""
