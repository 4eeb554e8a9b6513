/* diffplan board: the pages of a static evaluation board (no server, no network, no libraries).
 * Data comes from window.BOARD_INDEX (data/index.js) and, on a scenario page,
 * window.BOARD_SCENARIO (data/scn/<id>.js). Every text from a run file is set with textContent. */
"use strict";

const Board = (() => {
  const IDX = window.BOARD_INDEX;
  const AGENT_COLORS = {0: "#4c72b0", 1: "#dd8452", 2: "#8172b3", 3: "#7f7f7f"};
  const LIGHT_COLORS = {0: "#2ca02c", 1: "#ffbf00", 2: "#d62728"};
  const EGO = "#c44e52";
  const PLAN = "#1f77b4";
  const SHORT = {
    no_ego_at_fault_collisions: "collision", drivable_area_compliance: "drivable",
    driving_direction_compliance: "direction", ego_is_making_progress: "making progress",
    ego_progress_along_expert_route: "progress", time_to_collision_within_bound: "TTC",
    speed_limit_compliance: "speed limit", ego_is_comfortable: "comfort",
  };
  const short = (m) => SHORT[m] || m;

  function el(tag, attrs, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "text") e.textContent = v;
      else if (k === "cls") e.className = v;
      else e.setAttribute(k, v);
    }
    for (const c of children) if (c !== null && c !== undefined) e.append(c);
    return e;
  }
  const fmt = (v, d = 2) => (v === null || v === undefined || Number.isNaN(v) ? "-" : Number(v).toFixed(d));
  const pct = (v) => (v === null || v === undefined ? "-" : (100 * v).toFixed(1));
  const modeShort = (m) => (m === "nonreactive" ? "NR" : m === "reactive" ? "R" : m);
  const scenarioById = () => Object.fromEntries(IDX.scenarios.map((s) => [s.id, s]));

  function select(id, label, options, all) {
    const s = el("select", {id});
    if (all) s.append(el("option", {value: "", text: all}));
    for (const [value, text] of options) s.append(el("option", {value: String(value), text}));
    return el("label", {}, label + " ", s);
  }

  function runLabel(k) {
    const r = IDX.runs[k];
    return `${r.name} (${r.planner}, ${modeShort(r.mode)})`;
  }

  /* ------------------------------------------------------------------ index: scenarios × runs */
  function index() {
    const app = document.getElementById("app");
    const scn = scenarioById();
    const uniq = (xs) => [...new Set(xs)].filter((x) => x).sort();
    app.append(el("h1", {text: "Scenarios × runs"}));
    const summary = el("table", {id: "runs", cls: "runs"});
    summary.append(el("tr", {}, ...["run", "planner", "mode", "scenarios", "score [95 % CI]", "source"]
      .map((h) => el("th", {text: h}))));
    IDX.runs.forEach((r) => summary.append(el("tr", {},
      el("td", {text: r.name}), el("td", {text: r.planner}), el("td", {text: modeShort(r.mode)}),
      el("td", {text: String(r.n)}), el("td", {text: `${fmt(r.score)} [${fmt(r.low)}, ${fmt(r.high)}]`}),
      el("td", {cls: "path", text: r.path}))));
    app.append(summary);
    const filters = el("div", {cls: "filters"},
      select("f-type", "type", uniq(IDX.scenarios.map((s) => s.type)).map((t) => [t, t]), "all"),
      select("f-source", "source", uniq(IDX.scenarios.map((s) => s.source)).map((t) => [t, t]), "all"),
      select("f-run", "run", IDX.runs.map((r, k) => [k, runLabel(k)]), "all"),
      select("f-metric", "metric below 1", IDX.metrics.map((m) => [m, short(m)]), "any"),
      select("f-zeroed", "zeroed by", uniq(IDX.rows.map((r) => r.zeroed_by)).map((t) => [t, short(t)]), "any"),
      el("label", {}, "id ", el("input", {id: "f-id", type: "search", placeholder: "part of an id"})),
      el("span", {id: "count"}));
    app.append(filters);
    const cols = [
      {key: "scenario", label: "scenario", get: (r) => r.scenario},
      {key: "type", label: "type", get: (r) => scn[r.scenario].type},
      {key: "source", label: "source", get: (r) => scn[r.scenario].source},
      {key: "run", label: "run", get: (r) => IDX.runs[r.run].name},
      {key: "mode", label: "mode", get: (r) => modeShort(IDX.runs[r.run].mode)},
      {key: "score", label: "score", get: (r) => r.score, num: true},
      ...IDX.metrics.map((m, i) => ({key: "m:" + m, label: short(m), get: (r) => r.metrics[i], num: true})),
      {key: "failure", label: "failure", get: (r) => r.failure},
    ];
    const table = el("table", {id: "scores", cls: "scores"});
    const head = el("tr");
    cols.forEach((c) => head.append(el("th", {"data-key": c.key, title: "sort", text: c.label})));
    table.append(el("thead", {}, head));
    const body = el("tbody");
    table.append(body);
    app.append(table);
    let sortKey = "scenario", sortDir = 1;
    const cmp = (a, b) => {
      const c = cols.find((x) => x.key === sortKey);
      let va = c.get(a), vb = c.get(b);
      if (c.num) { va = va === null ? -1 : va; vb = vb === null ? -1 : vb; }
      if (va < vb) return -sortDir;
      if (va > vb) return sortDir;
      return a.scenario < b.scenario ? -1 : a.scenario > b.scenario ? 1 : a.run - b.run;
    };
    function render() {
      const v = (id) => document.getElementById(id).value;
      const type = v("f-type"), source = v("f-source"), run = v("f-run"), metric = v("f-metric");
      const zeroed = v("f-zeroed"), text = v("f-id").trim().toLowerCase();
      const mi = IDX.metrics.indexOf(metric);
      const rows = IDX.rows.filter((r) => (!type || scn[r.scenario].type === type)
        && (!source || scn[r.scenario].source === source) && (run === "" || r.run === Number(run))
        && (mi < 0 || (r.metrics[mi] !== null && r.metrics[mi] < 1)) && (!zeroed || r.zeroed_by === zeroed)
        && (!text || r.scenario.toLowerCase().includes(text))).sort(cmp);
      body.replaceChildren(...rows.map((r) => {
        const tr = el("tr", {"data-scenario": r.scenario, "data-run": String(r.run)});
        cols.forEach((c) => {
          const value = c.get(r);
          if (c.key === "scenario") {
            tr.append(el("td", {}, el("a", {href: scn[r.scenario].page, text: value})));
          } else if (c.num) {
            const td = el("td", {cls: "num" + (value !== null && value < 1 ? " low" : ""),
              text: c.key === "score" ? pct(value) : fmt(value)});
            tr.append(td);
          } else tr.append(el("td", {text: value}));
        });
        return tr;
      }));
      document.getElementById("count").textContent = `${rows.length} of ${IDX.rows.length} rows`;
      head.querySelectorAll("th").forEach((th) => {
        th.dataset.sorted = th.dataset.key === sortKey ? (sortDir > 0 ? "asc" : "desc") : "";
      });
    }
    head.addEventListener("click", (ev) => {
      const key = ev.target.dataset && ev.target.dataset.key;
      if (!key) return;
      sortDir = key === sortKey ? -sortDir : (cols.find((c) => c.key === key).num ? -1 : 1);
      sortKey = key;
      render();
    });
    filters.addEventListener("input", render);
    filters.addEventListener("change", render);
    render();
  }

  /* ------------------------------------------------------------------ paired view */
  function paired() {
    const app = document.getElementById("app");
    const scn = scenarioById();
    app.append(el("h1", {text: "Paired comparison"}));
    if (IDX.runs.length < 2) { app.append(el("p", {text: "The board holds one run: nothing to pair."})); return; }
    const opts = IDX.runs.map((r, k) => [k, runLabel(k)]);
    const pick = el("div", {cls: "filters"}, select("p-a", "A (reference)", opts), select("p-b", "B", opts));
    app.append(pick);
    const params = new URLSearchParams(window.location.search);
    document.getElementById("p-a").value = params.get("a") || "0";
    document.getElementById("p-b").value = params.get("b") || "1";
    const verdict = el("p", {id: "verdict"});
    const table = el("table", {id: "pairs", cls: "scores"});
    app.append(verdict, table);
    function render() {
      const a = Number(document.getElementById("p-a").value), b = Number(document.getElementById("p-b").value);
      const byA = Object.fromEntries(IDX.rows.filter((r) => r.run === a).map((r) => [r.scenario, r]));
      const common = IDX.rows.filter((r) => r.run === b && byA[r.scenario]).map((r) => ({
        id: r.scenario, a: byA[r.scenario], b: r, d: r.score - byA[r.scenario].score}));
      common.sort((x, y) => Math.abs(y.d) - Math.abs(x.d) || (x.id < y.id ? -1 : 1));
      const lo = Math.min(a, b), hi = Math.max(a, b), p = IDX.pairs[`${lo},${hi}`];
      if (a === b || !p) {
        verdict.textContent = "Pick two different runs.";
      } else {
        const s = a < b ? 1 : -1;  // stored as later − earlier run; swapped runs flip the interval
        const mean = s * p.mean, low = s > 0 ? p.low : -p.high, high = s > 0 ? p.high : -p.low;
        const better = s > 0 ? p.better : p.worse, worse = s > 0 ? p.worse : p.better;
        const sig = low > 0 ? "B better" : high < 0 ? "B worse" : "no significant difference";
        const modes = IDX.runs[a].mode !== IDX.runs[b].mode ? " (different closed-loop modes!)" : "";
        verdict.textContent = `B − A on ${p.n} common scenarios: ${fmt(mean)} [${fmt(low)}, ${fmt(high)}] `
          + `(95 % paired bootstrap), B better on ${better}, worse on ${worse}, same on ${p.same}: ${sig}${modes}`;
      }
      table.replaceChildren(el("tr", {}, ...["scenario", "type", "A score", "B score", "B − A", "A failure",
        "B failure"].map((h) => el("th", {text: h}))), ...common.map((c) => el("tr", {"data-scenario": c.id},
        el("td", {}, el("a", {href: scn[c.id].page, text: c.id})), el("td", {text: scn[c.id].type}),
        el("td", {cls: "num", text: pct(c.a.score)}), el("td", {cls: "num", text: pct(c.b.score)}),
        el("td", {cls: "num" + (c.d < 0 ? " low" : c.d > 0 ? " high" : ""), text: (100 * c.d).toFixed(1)}),
        el("td", {text: c.a.failure}), el("td", {text: c.b.failure}))));
    }
    pick.addEventListener("change", render);
    render();
  }

  /* ------------------------------------------------------------------ scenario page */
  function scenario() {
    const S = window.BOARD_SCENARIO;
    const app = document.getElementById("app");
    const info = scenarioById()[S.id];
    app.append(el("h1", {id: "scenario-id", text: S.id}),
      el("p", {text: `${info.type || "untyped"} · ${info.source}`}));
    const table = el("table", {id: "results", cls: "scores"});
    table.append(el("tr", {}, ...["run", "mode", "score", ...IDX.metrics.map(short), "failure reasons"]
      .map((h) => el("th", {text: h}))));
    S.results.forEach((r) => {
      const reasons = el("td", {cls: "reasons"});
      Object.entries(r.reasons).forEach(([k, v]) => reasons.append(el("div", {text: `${short(k)}: ${v}`})));
      if (!Object.keys(r.reasons).length && r.failure) reasons.append(el("div", {text: r.failure}));
      table.append(el("tr", {"data-run": String(r.run)}, el("td", {text: IDX.runs[r.run].name}),
        el("td", {text: modeShort(IDX.runs[r.run].mode)}), el("td", {cls: "num score", text: pct(r.score)}),
        ...r.metrics.map((m) => el("td", {cls: "num" + (m !== null && m < 1 ? " low" : ""), text: fmt(m)})),
        reasons));
    });
    app.append(table);
    (S.unreadable || []).forEach((u) => app.append(el("p", {cls: "unreadable",
      text: `${IDX.runs[u.run].name}: its rollout record could not be read (${u.error})`})));
    if (!S.rollouts.length) {
      app.append(el("p", {id: "no-rollouts",
        text: "No rollout recorded for this scenario (experiment results, or an evaluation run with --no-rollouts)."}));
      return;
    }
    const steps = Math.max(...S.rollouts.map((r) => r.times.length));
    const slider = el("input", {id: "time", type: "range", min: "0", max: String(steps - 1), value: "0"});
    const play = el("button", {id: "play", text: "play"});
    const clock = el("span", {id: "clock"});
    app.append(el("div", {cls: "player"}, play, slider, clock));
    app.append(el("p", {cls: "legend", text: "ego (red box, its driven path solid red) · plan (blue) and its "
      + "candidates (light blue) · expert's logged path (dotted) · route (green) · agents by type: vehicle blue, "
      + "pedestrian orange, cyclist purple, static grey, their predicted futures dashed · lights on their stop "
      + "lines"}));
    const grid = el("div", {cls: "rollouts"});
    app.append(grid);
    const views = S.rollouts.map((r) => {
      const canvas = el("canvas", {width: "420", height: "420", "data-run": String(r.run)});
      const caption = el("div", {cls: "caption"});
      grid.append(el("figure", {}, canvas, el("figcaption", {text: `${IDX.runs[r.run].name} · score ${pct(r.score)}`}),
        caption));
      return {r, canvas, caption, extent: 45};
    });
    function frame(k) {
      views.forEach((v) => draw(v, Math.min(k, v.r.times.length - 1)));
      clock.textContent = `t = ${(k * 0.1).toFixed(1)} s`;
    }
    let timer = null;
    play.addEventListener("click", () => {
      if (timer) { clearInterval(timer); timer = null; play.textContent = "play"; return; }
      play.textContent = "pause";
      timer = setInterval(() => {
        const k = (Number(slider.value) + 1) % steps;
        slider.value = String(k);
        frame(k);
      }, 100);
    });
    slider.addEventListener("input", () => frame(Number(slider.value)));
    window.boardViews = views;  // for tests and the console: each view's transform (toCanvas) and data
    frame(0);
  }

  function draw(v, k) {
    const {r, canvas, extent} = v;
    const ctx = canvas.getContext("2d");
    const W = canvas.width, H = canvas.height, scale = W / (2 * extent);
    const [cx, cy] = r.ego[k];
    const X = (x) => W / 2 + (x - cx) * scale, Y = (y) => H / 2 - (y - cy) * scale;
    v.toCanvas = (x, y) => [X(x), Y(y)];
    v.step = k;
    ctx.fillStyle = "#ffffff";
    ctx.fillRect(0, 0, W, H);
    const path = (pts, close) => {
      ctx.beginPath();
      let pen = false;
      for (const p of pts) {
        if (!p || p[0] === null || p[1] === null) { pen = false; continue; }
        if (pen) ctx.lineTo(X(p[0]), Y(p[1])); else ctx.moveTo(X(p[0]), Y(p[1]));
        pen = true;
      }
      if (close) ctx.closePath();
    };
    const stroke = (pts, color, width, dash) => {
      path(pts, false);
      ctx.strokeStyle = color; ctx.lineWidth = width; ctx.setLineDash(dash || []);
      ctx.stroke(); ctx.setLineDash([]);
    };
    const m = r.map;
    ctx.fillStyle = "#e6e6e6";
    m.drivable.forEach((ring) => { path(ring, true); ctx.fill(); });
    m.crosswalks.forEach((ring) => { path(ring, true); ctx.strokeStyle = "#999999"; ctx.lineWidth = 1; ctx.stroke(); });
    m.boundaries.forEach((b) => stroke(b, "#b0b0b0", 0.8));
    m.centerlines.forEach((c) => stroke(c, "#cccccc", 0.8, [4, 4]));
    m.route.forEach((c) => stroke(c, "rgba(85,168,104,0.5)", 3));
    stroke(r.expert, "#555555", 1, [2, 3]);
    const box = (x, y, h, len, wid, fill, edge) => {
      const c = Math.cos(h), s = Math.sin(h);
      const pts = [[len / 2, wid / 2], [-len / 2, wid / 2], [-len / 2, -wid / 2], [len / 2, -wid / 2]]
        .map(([a, b]) => [x + a * c - b * s, y + a * s + b * c]);
      path(pts, true);
      ctx.fillStyle = fill; ctx.fill();
      ctx.strokeStyle = edge; ctx.lineWidth = 0.8; ctx.stroke();
    };
    r.agents.forEach((track, i) => {
      const p = track[k];
      if (!p || p[0] === null) return;
      const [len, wid] = r.agent_size[i];
      box(p[0], p[1], p[2], len || 4.5, wid || 1.8, AGENT_COLORS[r.agent_types[i]] || "#7f7f7f", "#000000");
    });
    const plan = k < r.plans.length ? k : r.plans.length - 1;
    if (plan >= 0) {
      (r.predictions[plan] || []).forEach((p, i) => {
        const t = r.prediction_types[plan][i];
        if (t >= 0) stroke(p, AGENT_COLORS[t] || "#7f7f7f", 1.2, [3, 2]);
      });
      (r.candidates[plan] || []).forEach((c) => stroke([r.ego[k], ...c], "rgba(31,119,180,0.35)", 1));
      stroke([r.ego[k], ...r.plans[plan]], PLAN, 2.5);
    }
    m.stop_lines.forEach((line, i) => {  // lights on their stop lines, over the lanes and paths
      const state = r.lights[k] ? r.lights[k][i] : undefined;
      if (state in LIGHT_COLORS) stroke(line, LIGHT_COLORS[state], 4);
    });
    stroke(r.ego.slice(0, k + 1), EGO, 1.5);
    const [ex, ey, eh, ev] = r.ego[k];
    box(ex, ey, eh, r.ego_size[0], r.ego_size[1], EGO, "#000000");
    ctx.lineWidth = 2; ctx.strokeStyle = "#000000";  // a 10 m scale bar, bottom left
    ctx.beginPath(); ctx.moveTo(12, H - 14); ctx.lineTo(12 + 10 * scale, H - 14); ctx.stroke();
    ctx.fillStyle = "#000000"; ctx.font = "11px sans-serif"; ctx.fillText("10 m", 14, H - 19);
    v.caption.textContent = `t = ${r.times[k].toFixed(1)} s · v = ${ev.toFixed(1)} m/s · `
      + `${r.candidates[plan] ? r.candidates[plan].length : 0} candidates`;
  }

  function start() {
    const page = document.body.dataset.page;
    if (page === "index") index();
    else if (page === "paired") paired();
    else if (page === "scenario") scenario();
  }
  return {start, index, paired, scenario};
})();

Board.start();
