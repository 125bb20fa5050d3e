/**
 * chart.js — a small SVG line chart (no chart library, no dependencies).
 *
 *   import { lineChart, PALETTE } from "./chart.js";
 *   const c = lineChart(container, {
 *     title: "Reward", height: 150, xLabel: "step t", yLabel: "r",
 *     series: [{ name: "reward", points: [[0, 1.2], [1, -0.5], ...], color: "#0b6e8a", step: false }],
 *     marker: 12,              // optional vertical line at this x (the current step)
 *     onPick: (x) => {},       // optional: click / arrow keys on the chart pick the nearest x
 *     xDomain: [0, 100], yDomain: [-1, 1],   // optional fixed domains
 *     legend: true,            // a legend above the plot (default: when more than one series)
 *     bands: [{ x0: 31, x1: 38, label: "tip-lost", color: "#7b4fa0", pending: false }],
 *                              // optional shaded x ranges (both ends included: half a step beyond each)
 *     onSelect: (x0, x1) => {}, // optional: dragging across the plot selects the x range (x0 <= x1);
 *                              // a click without a drag still picks (onPick)
 *     marks: [{ x: 3, kind: "disagree", color: "#b3261e", label: "model: forward", at: "top" }],
 *                              // optional ticks at single x values: a thin line and a triangle at the
 *                              // top (pointing down) or at the bottom (at: "bottom", pointing up)
 *   });
 *   c.update({ series: [...] });   // re-render with changed options
 *   c.setMarker(13);               // move the marker only
 *   c.setBands([...]);             // redraw the bands only
 *   c.setMarks([...]);             // redraw the marks only
 *
 * Points with a null/NaN y leave a gap. `step: true` draws a staircase (for discrete actions), `dash: "4 3"`
 * a dashed line.
 * The SVG is role="img" with an aria-label naming the series and their last values.
 */

const NS = "http://www.w3.org/2000/svg";
export const PALETTE = ["#0b6e8a", "#c2571a", "#5b8c2a", "#7b4fa0", "#b3261e", "#3c6e9e", "#8a6d00", "#4a5a63",
  "#c0609a", "#2a9d8f", "#6d4c41", "#d4a000"];

function s(tag, attrs = {}, text) {
  const n = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== null && v !== undefined) n.setAttribute(k, String(v));
  if (text !== undefined) n.textContent = text;
  return n;
}

/** About `count` round tick values covering [lo, hi]. */
export function ticks(lo, hi, count = 5) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / Math.max(count, 1);
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((st) => raw <= st) || 10 * mag;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  return out;
}

function fmtTick(v) {
  const a = Math.abs(v);
  if (a === 0) return "0";
  if (a >= 1e4 || a < 1e-3) return v.toExponential(0);
  if (a >= 100) return v.toFixed(0);
  if (a >= 1) return String(Number(v.toFixed(2)));
  return String(Number(v.toPrecision(2)));
}

const finite = (v) => typeof v === "number" && Number.isFinite(v);

function extent(values, fallback) {
  let lo = Infinity, hi = -Infinity;
  for (const v of values) if (finite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (lo === Infinity) return fallback;
  if (lo === hi) { const d = Math.abs(lo) * 0.1 || 1; lo -= d; hi += d; }
  return [lo, hi];
}

export function lineChart(container, options) {
  let opts = { height: 160, series: [], ...options };
  const wrap = document.createElement("div");
  wrap.className = "chart-wrap";
  container.append(wrap);
  let svg = null, geom = null, markerLine = null, bandLayer = null, markLayer = null;

  function render() {
    const width = Math.max(wrap.clientWidth || container.clientWidth || 600, 240);
    const height = opts.height;
    const m = { top: opts.title ? 22 : 10, right: 14, bottom: opts.xLabel ? 32 : 22, left: 52 };
    const series = (opts.series || []).map((sr, i) => ({ color: PALETTE[i % PALETTE.length], ...sr }));
    const xs = series.flatMap((sr) => sr.points.map((p) => p[0]));
    const ys = series.flatMap((sr) => sr.points.map((p) => p[1]));
    const [x0, x1] = opts.xDomain || extent(xs, [0, 1]);
    let [y0, y1] = opts.yDomain || extent(ys, [0, 1]);
    if (!opts.yDomain) { const pad = (y1 - y0) * 0.06; y0 -= pad; y1 += pad; }
    const iw = width - m.left - m.right, ih = height - m.top - m.bottom;
    const X = (v) => m.left + ((v - x0) / (x1 - x0 || 1)) * iw;
    const Y = (v) => m.top + (1 - (v - y0) / (y1 - y0 || 1)) * ih;
    geom = { X, x0, x1, m, iw, ih, xs: [...new Set(xs)].sort((a, b) => a - b) };

    const last = series.map((sr) => {
      const p = [...sr.points].reverse().find((q) => finite(q[1]));
      return `${sr.name} ${p ? fmtTick(p[1]) : "none"}`;
    }).join(", ");
    const root = s("svg", { class: "chart", width: "100%", height, viewBox: `0 0 ${width} ${height}`,
      role: "img", "aria-label": `${opts.title || "chart"}: ${series.length ? last : "no data"}` });
    if (opts.title) root.append(s("text", { class: "title", x: m.left, y: 14 }, opts.title));

    const grid = s("g", { class: "grid" }), axis = s("g", { class: "axis" });
    for (const v of ticks(y0, y1, Math.max(2, Math.round(ih / 32)))) {
      grid.append(s("line", { x1: m.left, x2: m.left + iw, y1: Y(v), y2: Y(v) }));
      axis.append(s("text", { x: m.left - 6, y: Y(v) + 3.5, "text-anchor": "end" }, fmtTick(v)));
    }
    for (const v of ticks(x0, x1, Math.max(2, Math.round(iw / 90)))) {
      axis.append(s("line", { x1: X(v), x2: X(v), y1: m.top + ih, y2: m.top + ih + 4 }));
      axis.append(s("text", { x: X(v), y: m.top + ih + 15, "text-anchor": "middle" }, fmtTick(v)));
    }
    axis.append(s("path", { d: `M${m.left},${m.top}V${m.top + ih}H${m.left + iw}`, fill: "none" }));
    if (opts.xLabel) axis.append(s("text", { x: m.left + iw, y: height - 4, "text-anchor": "end" }, opts.xLabel));
    if (opts.yLabel) axis.append(s("text", { x: 4, y: m.top - 8 }, opts.yLabel));
    bandLayer = s("g", { class: "bands" });
    root.append(grid, bandLayer, axis);

    if (!series.some((sr) => sr.points.some((p) => finite(p[1])))) {
      root.append(s("text", { class: "empty", x: m.left + iw / 2, y: m.top + ih / 2, "text-anchor": "middle" },
        opts.emptyText || "no data yet"));
    }
    for (const sr of series) {
      let d = "", pen = false, prevY = null;
      for (const [x, y] of sr.points) {
        if (!finite(y)) { pen = false; continue; }
        if (!pen) d += `M${X(x).toFixed(1)},${Y(y).toFixed(1)}`;
        else if (sr.step) d += `H${X(x).toFixed(1)}V${Y(y).toFixed(1)}`;
        else d += `L${X(x).toFixed(1)},${Y(y).toFixed(1)}`;
        pen = true; prevY = y;
      }
      if (sr.step && pen && prevY !== null) d += `H${(X(x1)).toFixed(1)}`;
      root.append(s("path", { d, fill: "none", stroke: sr.color, "stroke-width": sr.width || 1.6,
        "stroke-linejoin": "round", "stroke-dasharray": sr.dash ?? null, "data-series": sr.name }));
      if (sr.dots || sr.points.length <= 2) {
        for (const [x, y] of sr.points) if (finite(y)) root.append(s("circle", { cx: X(x), cy: Y(y), r: 2.5, fill: sr.color }));
      }
    }
    markLayer = s("g", { class: "marks" });
    markerLine = s("line", { class: "marker", y1: m.top, y2: m.top + ih, visibility: "hidden" });
    root.append(markLayer, markerLine);

    const xAt = (ev) => {
      const r = root.getBoundingClientRect();
      const px = ((ev.clientX - r.left) / r.width) * width;
      return x0 + ((px - m.left) / iw) * (x1 - x0);
    };
    let drag = null, dragged = false; // drag: {from, px, rect} while the button is down
    if (opts.onSelect) {
      root.addEventListener("pointerdown", (ev) => {
        if (ev.button !== 0) return;
        drag = { from: xAt(ev), px: ev.clientX, rect: null };
        dragged = false;
        root.setPointerCapture?.(ev.pointerId);
      });
      root.addEventListener("pointermove", (ev) => {
        if (!drag) return;
        if (!drag.rect && Math.abs(ev.clientX - drag.px) < 5) return; // a click that trembled
        const a = nearestX(Math.min(drag.from, xAt(ev))), b = nearestX(Math.max(drag.from, xAt(ev)));
        if (!drag.rect) { drag.rect = bandRect(a, b, { class: "band selecting" }); bandLayer.append(drag.rect); }
        const [left, w] = bandSpan(a, b);
        drag.rect.setAttribute("x", left); drag.rect.setAttribute("width", w);
      });
      const end = (ev, cancel) => {
        if (!drag) return;
        const d = drag;
        drag = null;
        if (!d.rect) return;
        d.rect.remove();
        dragged = true; // the click that follows this pointerup is the drag's, not a pick
        setTimeout(() => { dragged = false; }); // (and there may be none: released outside)
        if (cancel) return;
        const to = xAt(ev);
        opts.onSelect(nearestX(Math.min(d.from, to)), nearestX(Math.max(d.from, to)));
      };
      root.addEventListener("pointerup", (ev) => end(ev, false));
      root.addEventListener("pointercancel", (ev) => end(ev, true));
    }
    if (opts.onPick || opts.onSelect) root.style.cursor = "crosshair";
    if (opts.onPick) {
      root.addEventListener("click", (ev) => {
        if (dragged) { dragged = false; return; }
        opts.onPick(nearestX(xAt(ev)));
      });
    }

    const legendOn = opts.legend ?? series.length > 1;
    const legend = legendOn ? document.createElement("div") : null;
    if (legend) {
      legend.className = "legend";
      for (const sr of series) {
        const item = document.createElement("span");
        const sw = document.createElement("i");
        sw.style.background = sr.color;
        item.append(sw, sr.name);
        legend.append(item);
      }
    }
    wrap.replaceChildren(...(legend ? [legend] : []), root);
    svg = root;
    setMarker(opts.marker);
    setBands(opts.bands);
    setMarks(opts.marks);
  }

  function setMarks(marks) {
    opts.marks = marks;
    if (!markLayer || !geom) return;
    markLayer.replaceChildren();
    const { X, m, ih, x0, x1 } = geom;
    for (const mk of marks || []) {
      if (!finite(mk.x) || mk.x < x0 || mk.x > x1) continue;
      const px = X(mk.x), color = mk.color || "#b3261e";
      const g = s("g", { class: `mark ${mk.kind || ""}`.trim(), "data-x": mk.x, "data-kind": mk.kind ?? null });
      g.append(s("line", { x1: px, x2: px, y1: m.top, y2: m.top + ih, stroke: color, "stroke-opacity": 0.35,
        "stroke-width": 1 }));
      const tri = mk.at === "bottom" ? `M${(px - 4).toFixed(1)},${m.top + ih}h8l-4,-6z` : `M${(px - 4).toFixed(1)},${m.top - 6}h8l-4,6z`;
      g.append(s("path", { d: tri, fill: color }));
      if (mk.label) g.append(s("title", {}, `${mk.label} (t = ${mk.x})`));
      markLayer.append(g);
    }
  }

  /** [left, width] in pixels of the steps x0..x1, half a step beyond each end, inside the plot. */
  function bandSpan(a, b) {
    const { X, m, iw } = geom;
    const half = Math.abs(X(1) - X(0)) / 2;
    const left = Math.max(m.left, Math.min(X(a), X(b)) - half);
    const right = Math.min(m.left + iw, Math.max(X(a), X(b)) + half);
    return [left, Math.max(right - left, 1)];
  }

  function bandRect(a, b, attrs = {}) {
    const [left, w] = bandSpan(a, b);
    return s("rect", { x: left, width: w, y: geom.m.top, height: geom.ih, ...attrs });
  }

  function setBands(bands) {
    opts.bands = bands;
    if (!bandLayer || !geom) return;
    bandLayer.replaceChildren();
    for (const b of bands || []) {
      if (!finite(b.x0) || !finite(b.x1)) continue;
      const r = bandRect(b.x0, b.x1, { class: b.pending ? "band pending" : "band", fill: b.color,
        "data-label": b.label ?? null, "data-x0": b.x0, "data-x1": b.x1 });
      if (b.label) r.append(s("title", {}, `${b.label}: ${b.x0}–${b.x1}`));
      bandLayer.append(r);
      const [left, w] = bandSpan(b.x0, b.x1);
      if (b.label && !b.pending && w > 40) bandLayer.append(s("text", { class: "band-label", x: left + 3, y: geom.m.top + 10 }, b.label));
    }
  }

  function nearestX(x) {
    if (!geom || !geom.xs.length) return x;
    let best = geom.xs[0];
    for (const v of geom.xs) if (Math.abs(v - x) < Math.abs(best - x)) best = v;
    return best;
  }

  function setMarker(x) {
    opts.marker = x;
    if (!markerLine || !geom) return;
    if (!finite(x)) { markerLine.setAttribute("visibility", "hidden"); return; }
    const px = geom.X(x);
    markerLine.setAttribute("x1", px);
    markerLine.setAttribute("x2", px);
    markerLine.setAttribute("visibility", "visible");
  }

  render();
  let lastWidth = wrap.clientWidth;
  const ro = typeof ResizeObserver !== "undefined" ? new ResizeObserver(() => {
    if (Math.abs(wrap.clientWidth - lastWidth) > 4) { lastWidth = wrap.clientWidth; render(); }
  }) : null;
  if (ro) ro.observe(wrap);

  return {
    get svg() { return svg; },
    element: wrap,
    update(next) { opts = { ...opts, ...next }; render(); },
    setMarker,
    setBands,
    setMarks,
    destroy() { if (ro) ro.disconnect(); wrap.remove(); },
  };
}
