/* telecath: age at display of every frame, the page's mirror of app/net/delay_stats.py's ages_at_display
 * (tests/net/test_ages_js_mirror.py runs both on the same inputs). A frame the page never drew (replaced
 * newest-wins at a site, or received between two draws) counts as shown when a newer frame is drawn.
 * Works as a classic <script> (window.TelecathAges) and as a CommonJS module (require). */
(function (root, factory) {
  const api = factory();
  if (typeof module === "object" && module.exports) module.exports = api;
  else root.TelecathAges = api;
})(typeof self !== "undefined" ? self : this, function () {
  "use strict";

  // captures: [[id, t_capture]] of the frames observed; draws: [[id, t_drawn]]; ids in [firstId, lastId] counted.
  // Returns {ages: [[id, t_capture, t_shown, shown_by (null: not shown, censored), estimated]], notShown, unbracketed}.
  function agesAtDisplay(captures, draws, firstId, lastId, censorAt) {
    const cap = new Map(captures);
    if (!cap.size) return { ages: [], notShown: 0, unbracketed: 0 };
    const known = Array.from(cap.keys()).sort((a, b) => a - b);
    const lo = firstId === undefined || firstId === null ? known[0] : firstId;
    const hi = lastId === undefined || lastId === null ? known[known.length - 1] : lastId;
    const shown = new Map();
    let upto = lo - 1;
    const sorted = draws.slice().sort((a, b) => (a[1] - b[1]) || (a[0] - b[0]));
    for (const [k, t] of sorted) {
      if (k <= upto) continue;
      for (let i = upto + 1; i <= Math.min(k, hi); i++) shown.set(i, [t, k]);
      upto = k;
      if (upto >= hi) break;
    }
    const interpolated = (i) => {
      let j = 0; // first known id >= i
      while (j < known.length && known[j] < i) j++;
      if (j === 0 || j === known.length) return null;
      const a = known[j - 1], b = known[j];
      return cap.get(a) + Math.floor(((cap.get(b) - cap.get(a)) * (i - a)) / (b - a));
    };
    const ages = [];
    let notShown = 0, unbracketed = 0;
    for (let i = lo; i <= hi; i++) {
      const by = shown.get(i);
      let t = cap.get(i), est = false;
      if (t === undefined) {
        t = interpolated(i);
        if (t === null) { unbracketed++; continue; }
        est = true;
      }
      if (by === undefined) {
        notShown++;
        if (censorAt !== undefined && censorAt !== null) ages.push([i, t, Math.max(censorAt, t), null, est]);
        continue;
      }
      ages.push([i, t, by[0], by[1], est]);
    }
    return { ages, notShown, unbracketed };
  }

  // The page's clock filter (docs/protocol.md, "The page's clock"): the offset of the operation site's clock
  // from the page's, from ping/pong exchanges, by the NTP minimum-delay filter over the last `window` exchanges
  // (the oldest of equal round trips wins). It is app/net/clock.py's ClockSync without drift tracking and
  // without the drift allowance in the error (tests/net/test_ages_js_mirror.py runs both on the same samples).
  // add() returns {offset, delay} of the sample in use (offset = remote minus local, error = delay / 2), or null
  // for an impossible exchange (negative round trip or turnaround), which is ignored.
  function clockFilter(window) {
    const samples = [];
    return {
      add(t0, t1, t2, t3) {
        const delay = (t3 - t0) - (t2 - t1);
        if (delay < 0 || t3 < t0 || t2 < t1) return null;
        samples.push({ offset: ((t1 - t0) + (t2 - t3)) / 2, delay });
        if (samples.length > window) samples.shift();
        return samples.reduce((a, b) => (b.delay < a.delay ? b : a));
      },
    };
  }

  return { agesAtDisplay, clockFilter };
});
