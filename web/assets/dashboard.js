// icod's dashboard: live parts of server-rendered pages. Every number shown comes from the
// server; this script only asks for fresh copies when the event stream says something changed,
// and draws the learning curves (with uPlot) from the API's downsampled series.
"use strict";

const icod = (() => {
  // At most one run of `key` per second; asked again meanwhile, the newest ask runs once after.
  const pending = new Map();
  function throttled(key, fn, ms = 1000) {
    const p = pending.get(key);
    if (p) { p.again = fn; return; }
    const entry = { again: null };
    pending.set(key, entry);
    Promise.resolve().then(fn).catch((e) => console.warn(key, e)).finally(() => setTimeout(() => {
      pending.delete(key);
      if (entry.again) throttled(key, entry.again, ms);
    }, ms));
  }

  // Fetches `?fragment=NAME` of this page and swaps it into [data-fragment=NAME].
  function refresh(name) {
    throttled("fragment:" + name, async () => {
      const el = document.querySelector(`[data-fragment="${name}"]`);
      if (!el) return;
      const url = new URL(location.href);
      url.searchParams.set("fragment", name);
      const r = await fetch(url, { credentials: "same-origin" });
      if (r.ok) {
        el.innerHTML = await r.text();
        document.dispatchEvent(new CustomEvent("icod:refreshed", { detail: name }));
      }
    });
  }

  // The SSE stream: handlers.any for every event, handlers.chain/stage/evaluation/progress by type.
  function live(handlers) {
    const dot = document.getElementById("live");
    const es = new EventSource("/api/v1/events");
    es.onopen = () => { if (dot) dot.classList.add("on"); };
    es.onerror = () => { if (dot) dot.classList.remove("on"); };
    for (const type of ["chain", "stage", "evaluation", "progress", "lagged"]) {
      es.addEventListener(type, (e) => {
        let data = {};
        try { data = JSON.parse(e.data); } catch (_) { /* lagged carries a count only */ }
        if (handlers[type]) handlers[type](data);
        if (handlers.any) handlers.any(data, type);
      });
    }
    return es;
  }

  const COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b",
                   "#e377c2", "#17becf", "#bcbd22", "#7f7f7f"];

  // One uPlot per group; rebuilt when its set of series changes, else given new data.
  const charts = new Map();
  function draw(group, series) {
    const fig = document.getElementById("chart-" + group);
    if (!fig) return;
    const keys = Object.keys(series).sort();
    fig.hidden = keys.length === 0;
    if (keys.length === 0) return;
    // uPlot wants one x array: the union of the series' iterations, gaps as null.
    const xs = [...new Set(keys.flatMap((k) => series[k].iterations))].sort((a, b) => a - b);
    const index = new Map(xs.map((x, i) => [x, i]));
    const data = [xs];
    let points = 0;
    for (const k of keys) {
      const ys = new Array(xs.length).fill(null);
      series[k].iterations.forEach((it, i) => { ys[index.get(it)] = series[k].values[i]; });
      points += series[k].iterations.length;
      data.push(ys);
    }
    const plot = fig.querySelector(".plot");
    const old = charts.get(group);
    const sameKeys = old && old.keys.join() === keys.join();
    if (sameKeys) {
      old.u.setData(data);
    } else {
      if (old) old.u.destroy();
      const opts = {
        width: Math.max(320, plot.clientWidth || 480),
        height: 220,
        scales: { x: { time: false } },
        axes: [{ label: "iteration" }, {}],
        series: [{ label: "iteration" }].concat(keys.map((k, i) => ({
          label: k,
          stroke: COLOURS[i % COLOURS.length],
          spanGaps: true,
          points: { show: group === "validation" || xs.length < 30 },
        }))),
      };
      charts.set(group, { keys, u: new uPlot(opts, data, plot) });
    }
    fig.dataset.points = String(points);
    fig.dataset.series = keys.join(",");
  }

  async function loadCurves(stageId) {
    if (!stageId) return;
    const r = await fetch(`/api/v1/stages/${stageId}/metrics?max_points=400`,
                          { credentials: "same-origin" });
    if (!r.ok) return;
    const body = await r.json();
    // Another stage was picked while this one loaded: its own load draws.
    if (document.getElementById("curves").dataset.stageId !== stageId) return;
    const groups = { loss: {}, kd: {}, lambda: {}, gamma: {}, validation: {} };
    // The server says which chart each series is drawn in (icod_api::metric::chart_of).
    for (const [key, s] of Object.entries(body.series)) {
      if (s.chart) groups[s.chart][key] = s;
    }
    for (const [g, series] of Object.entries(groups)) draw(g, series);
    const curves = document.getElementById("curves");
    curves.dataset.loaded = String(Number(curves.dataset.loaded || 0) + 1);
  }

  function chainPage(chainId) {
    const curves = document.getElementById("curves");
    const showStage = (id) => {
      curves.dataset.stageId = id;
      const box = document.querySelector(`.stage[data-stage-id="${id}"]`);
      document.getElementById("curves-stage").textContent = box ? "of " + box.dataset.stage : "";
      document.querySelectorAll(".stage").forEach((b) =>
        b.classList.toggle("selected", b.dataset.stageId === id));
      throttled("curves", () => loadCurves(id));
    };
    // A click on a stage box shows its curves without leaving the page.
    document.getElementById("boxes").addEventListener("click", (e) => {
      const box = e.target.closest(".stage");
      if (!box) return;
      e.preventDefault();
      history.replaceState(null, "", "?stage=" + box.dataset.stageId);
      showStage(box.dataset.stageId);
    });
    document.addEventListener("icod:refreshed", (e) => {
      if (e.detail === "boxes") showStage(curves.dataset.stageId);
    });
    showStage(curves.dataset.stageId);
    live({
      progress: (ev) => {
        if (ev.chain_id !== chainId) return;
        refresh("boxes");
        if (ev.stage_id === curves.dataset.stageId) throttled("curves", () => loadCurves(ev.stage_id));
      },
      stage: (ev) => {
        if (ev.chain_id !== chainId) return;
        refresh("boxes");
        refresh("tables");
        refresh("header");
      },
      evaluation: (ev) => {
        if (ev.chain_id !== chainId) return;
        refresh("boxes");
        if (ev.stage_id === curves.dataset.stageId) throttled("curves", () => loadCurves(ev.stage_id));
      },
      chain: (ev) => {
        if (ev.chain_id !== chainId) return;
        refresh("header");
        refresh("tables");
      },
      lagged: () => { refresh("boxes"); refresh("tables"); refresh("header"); },
    });
  }

  return { live, refresh, chainPage };
})();
