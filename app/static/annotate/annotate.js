// The annotation page: a keyboard-driven walk through one sample at a time.
// Every call goes through the JSON API (app/api.py); the 3D view is the viser iframe, whose
// picked points reach this page by a long poll of /annotate/view/<view> (app/viewer.py explains
// the binding and the long poll).
"use strict";

(function () {
  const cfg = JSON.parse(document.getElementById("annotate-config").textContent);
  const csrf = document.querySelector('meta[name="csrf-token"]').content;
  const root = document.getElementById("annotate");
  const $ = (id) => document.getElementById(id);

  // every answer's key, label and point names come from the server (app/annotate.py)
  const ACTIONS = Object.fromEntries(cfg.actions.map((a) => [a.key, a.value]));
  const POINT_LABELS = Object.fromEntries(cfg.actions.map((a) => [a.value, a.points]));
  const TABLE_TARGETS = Object.fromEntries(cfg.actions.map((a) => [a.value, a.targets]));
  const LABELS = { 3: "equal", 4: "cant_tell" };
  const SKIP_REASONS = Object.fromEntries(cfg.skip_reasons.map((r) => [r.key, r.value]));

  let s = null; // the sample being answered, see fresh()
  let busy = false;
  let viewVersion = -1;
  let colourBy = "rgb"; // the cloud's colours: the camera's, or the model's predicted NOCS (key c)
  let heartbeat = null;

  function fresh(lease, sample) {
    return {
      lease, sample, step: "action", action: null, reason: "", points: [], problems: [], answers: [], skipFrom: null,
      refusal: null, clickRefusal: null, bestUnasked: null, pairsShown: "both",
      bestVsAll: null, key: crypto.randomUUID(), started: performance.now(),
    };
  }

  async function api(url, options = {}) {
    const response = await fetch(url, {
      credentials: "same-origin",
      ...options,
      headers: { "Content-Type": "application/json", Accept: "application/json", "X-CSRFToken": csrf,
                 ...(options.headers || {}) },
    });
    const body = await response.json().catch(() => ({ error: `HTTP ${response.status}` }));
    if (!response.ok) throw new Error(body.error || `HTTP ${response.status}`);
    return body;
  }
  const post = (url, body) => api(url, { method: "POST", body: JSON.stringify(body) });

  function message(text, isError) {
    const box = $("message");
    box.hidden = !text;
    box.textContent = text || "";
    box.classList.toggle("error", Boolean(isError));
  }

  function needed() { return (s && s.action) ? POINT_LABELS[s.action].length : 0; }
  function questions() { return s ? s.sample.comparisons : []; }

  // the steps an answer walks through, given its action type
  function steps() {
    const action = s.action;
    if (action === null) return ["action"];
    if (action === "invalid") return ["action", "reason", "review"];
    if (action === "done") return ["action", "review"];
    const list = ["action", "points"];
    if (action === "fling") {
      questions().forEach((_, i) => list.push(`compare${i}`));
      if (!s.bestUnasked) list.push("best");
    }
    list.push("review");
    return list;
  }
  function go(step) { s.step = step; render(); syncView(); }
  function forward() { const list = steps(); go(list[list.indexOf(s.step) + 1]); }
  function back() {
    if (s.step === "skip") { go(s.skipFrom); return; }
    if (s.step === "action") return;
    const list = steps();
    let previous = list[list.indexOf(s.step) - 1];
    if (previous === "points") { s.points.pop(); s.refusal = null; s.bestUnasked = null; }
    if (previous.startsWith("compare")) s.answers.pop();
    if (previous === "best") s.bestVsAll = null;
    if (previous === "action") { s.action = null; s.points = []; s.answers = []; }
    go(previous);
  }

  // the pairs of comparison i as shown on screen: A first, B second
  function shownPairs(i) {
    const q = questions()[i];
    const other = q.shown_first === "first" ? "second" : "first";
    return { q, A: q[q.shown_first], B: q[other] };
  }

  function overlay() {
    const empty = { points: [], labels: [], capacity: 0, pairs: [], show_candidates: false, colour: colourBy };
    if (!s) return empty;
    if (s.step === "points") {
      return { ...empty, points: s.points, labels: POINT_LABELS[s.action] || [], capacity: needed(),
               show_candidates: s.action === "fling", table_targets: TABLE_TARGETS[s.action] || [] };
    }
    if (s.step.startsWith("compare")) {
      const { A, B } = shownPairs(Number(s.step.slice(7)));
      const pairs = [{ name: "A", xyz: A.xyz }, { name: "B", xyz: B.xyz }];
      return { ...empty, pairs: pairs.filter((p) => s.pairsShown === "both" || p.name === s.pairsShown) };
    }
    if (s.step === "best") {
      return { ...empty, pairs: [{ name: "A", xyz: s.points }], show_candidates: true };
    }
    return { ...empty, points: s.points, labels: POINT_LABELS[s.action] || [] };
  }

  // The 3D view follows the page, never the other way round: a change is sent after the browser
  // has painted the panel (a frame, then a task), and while one is on its way further changes
  // wait and go as one, the latest. Under software WebGL every redraw of the view holds up the
  // whole browser's next frame; sixteen judgements pressed in a row are one redraw, not sixteen.
  let viewDirty = false;
  let viewSending = false;
  function syncView() {
    if (!cfg.view || !s) return;
    viewDirty = true;
    if (!viewSending) requestAnimationFrame(() => setTimeout(flushView, 0));
  }

  async function flushView() {
    if (viewSending || !viewDirty || !s) return;
    viewSending = true;
    viewDirty = false;
    try {
      const state = await post(cfg.urls.view, { token: s.lease.token, overlay: overlay() });
      viewVersion = Math.max(viewVersion, state.version);
      if (s && s.step === "points") { s.problems = state.problems || []; s.clickRefusal = state.click_refusal; render(); }
      showViewState(state);
    } catch (error) { message(`3D view: ${error.message}`, true); }
    viewSending = false;
    if (viewDirty) flushView();
  }

  // connected null: no sample leased, so the view has nothing to show
  function showViewState(state) {
    $("view-status").textContent = state.connected === null ? "3D view: no sample to show"
      : (!state.connected ? "3D view: connecting…"
        : (state.sample_id === null ? "3D view: connected, no sample (its lease ended)" : "3D view: connected"));
    $("view-status").dataset.connected = state.connected ? "yes" : "no";
    $("view-colour").textContent = state.colour_note ? `c: ${state.colour_note}`
      : (state.colour === "nocs" ? "coloured by the model's predicted NOCS (c: camera colours)" : "");
    $("view-colour").classList.toggle("problem", Boolean(state.colour_note));
    $("view-status").dataset.sample = state.sample_id ?? "";
  }

  const sleep = (ms) => new Promise((done) => setTimeout(done, ms));

  // The 3D view's changes, pushed: each request waits on the server until the view is no longer
  // at viewVersion (a click, a connection, a new or an ended sample), so a click shows here as
  // soon as viser reports it. A server with every waiting slot taken answers at once with retry_ms.
  async function watchView() {
    for (;;) {
      let state;
      try { state = await api(`${cfg.urls.view_changes}?after=${viewVersion}`); } catch (error) {
        await sleep(1000); // the server restarting, or the page's session gone: ask again later
        continue;
      }
      if (busy) { await sleep(50); continue; } // a request of the page is in flight: apply after it
      showViewState(s ? state : { connected: null });
      if (state.version > viewVersion) {
        viewVersion = state.version;
        if (s && state.sample_id === s.sample.sample_id && s.step === "points") {
          const grew = state.points.length > s.points.length;
          s.points = state.points;
          s.problems = state.problems || [];
          s.clickRefusal = state.click_refusal; // a click off the cloth: not taken, and why
          if (grew && s.points.length === needed() && !s.problems.some(Boolean)) pointsDone(); else render();
          root.focus(); // take the keyboard back from the iframe after a click (after drawing: it is slow)
        }
      }
      if (state.retry_ms) await sleep(state.retry_ms);
    }
  }

  // the points are complete: ask the server whether it would take them (and whether
  // best-vs-all is asked for this pair) before moving on, so a refusal never waits for submit
  async function pointsDone() {
    busy = true;
    try {
      const verdict = await post(cfg.urls.check, { token: s.lease.token, action: s.action, points: s.points });
      s.refusal = verdict.refusal;
      s.bestUnasked = verdict.best_vs_all_unasked;
    } catch (error) { s.refusal = error.message; }
    busy = false;
    if (s.refusal) render(); else forward();
  }

  function li(keys, text) { return `<li><kbd>${keys}</kbd> ${text}</li>`; }
  // what to click for point i: a place target goes where the click meets the table
  function clickText(i) {
    return TABLE_TARGETS[s.action].includes(i) ? "<b>click it</b> (on the cloth or the bare table)" : "<b>click it</b> (on the cloth)";
  }

  // a picked point, or why the server would refuse it (checked as it is clicked)
  function pointText(problem) {
    return problem ? `<span class='swatch bad'></span><span class='problem'>refused: ${escapeHtml(problem)}; <kbd>u</kbd> undoes it</span>`
      : "<span class='swatch pick'></span>picked";
  }
  // a pair as what it grasps (from the predicted NOCS), its candidate numbers beside
  function pairText(pair) {
    if (!pair.candidates) return "your pair";
    const [left, right] = pair.candidates;
    const words = s.sample.candidate_words || [];
    const numbers = `candidates ${left} → ${right}`;
    // the words come from the model's predicted NOCS: an untrained model names every pair alike
    return words.length ? `${escapeHtml(words[left])} + ${escapeHtml(words[right])} ` +
      `<span class="muted guess">(the model's guess of where they lie; ${numbers})</span>` : `<span class="muted">(${numbers})</span>`;
  }

  function render() {
    root.dataset.step = s ? s.step : "empty";
    $("reason-form").hidden = !(s && s.step === "reason");
    // with nothing leased there is nothing to skip, go back from or refer to
    $("reference").hidden = !s;
    $("keys-always").hidden = !s;
    if (!s) {
      $("step-title").textContent = "Nothing to annotate";
      $("step-body").innerHTML = '<p>The queue is empty. <kbd>r</kbd> looks again.</p>';
      $("progress-step").textContent = "";
      $("sample-label").textContent = "";
      if (cfg.view) showViewState({ connected: null, sample_id: null });
      return;
    }
    const sample = s.sample;
    $("sample-label").textContent = `sample ${sample.sample_id} · episode ${sample.episode_id} step ${sample.step}` +
      ` (round ${sample.round_id}, #${sample.episode_index})`;
    const predicted = sample.prediction ? sample.prediction.action_type : "none";
    const probs = sample.prediction && sample.prediction.action_probabilities
      ? Object.entries(sample.prediction.action_probabilities).map(([k, v]) => `${k} ${(100 * v).toFixed(0)} %`).join(", ") : "";
    $("reference").innerHTML = `Robot executed <b>${sample.executed.action_type || "nothing"}</b>` +
      `${sample.executed.exploratory ? " (exploration)" : ""}; model predicted <b>${predicted}</b>` +
      (probs ? ` (${probs})` : "") + ". Answer: " + (s.action ? `<b>${s.action}</b>` : "–");
    const total = questions().length;
    let title = "", body = "", stepText = "";
    const step = s.step;
    if (step === "action") {
      title = "1 · Which action is best here?";
      body = "<ul class='keys'>" + cfg.actions.map((a) => li(a.key, a.label)).join("") + "</ul>";
      stepText = "action type";
    } else if (step === "skip") {
      title = "Skip this sample: why?";
      body = "<ul class='keys'>" + cfg.skip_reasons.map((r) => li(r.key, r.label)).join("") +
        li("Esc", "back to the sample") + "</ul><p class='muted'>It comes back to you only after every other sample.</p>";
      stepText = "skip";
    } else if (step === "reason") {
      title = "Why is the sample invalid?";
      stepText = "reason";
    } else if (step === "points") {
      const labels = POINT_LABELS[s.action];
      const canAccept = Boolean(sample.suggested_points[s.action]);
      const withheld = (sample.withheld_points || {})[s.action];
      title = `2 · Click the ${labels.length} ${s.action} points`;
      body = "<ol class='points'>" + labels.map((label, i) =>
        `<li>${label}: ${i < s.points.length ? pointText(s.problems[i]) : (i === s.points.length ? clickText(i) : "")}</li>`).join("") +
        "</ol><ul class='keys'>" + (canAccept ? li("a", "accept the model's points") : "") +
        li("u", "undo the last point") + "</ul>" +
        (withheld ? `<p class="withheld">The model's ${escapeHtml(s.action)} points are not offered: ${escapeHtml(withheld)}. ` +
          "Click them yourself.</p>" : "") +
        (s.clickRefusal ? `<p class="problem click-refusal">Click not taken: ${escapeHtml(s.clickRefusal)}.</p>` : "") +
        (s.refusal ? `<p class="problem refusal">The server would refuse these points: ${escapeHtml(s.refusal)}. <kbd>u</kbd> undoes the last one.</p>` : "") +
        (s.action === "fling" ? noComparisons() : "");
      stepText = `points ${s.points.length}/${labels.length}`;
    } else if (step.startsWith("compare")) {
      const i = Number(step.slice(7));
      const { A, B } = shownPairs(i);
      title = `3 · Which fling pair is better? (${i + 1}/${total})`;
      const hidden = (name) => (s.pairsShown === "both" || s.pairsShown === name ? "" : " hidden-pair");
      body = `<p class="pair${hidden("A")}"><span class="swatch A"></span>A: ${pairText(A)}</p>` +
        `<p class="pair${hidden("B")}"><span class="swatch B"></span>B: ${pairText(B)}</p><ul class='keys'>` +
        li("1", "A is better") + li("2", "B is better") + li("3", "equal") + li("4", "can't tell") +
        li("v", `flip the view: ${{ both: "both pairs", A: "only A", B: "only B" }[s.pairsShown]} shown`) + "</ul>";
      stepText = `comparison ${i + 1}/${total}`;
    } else if (step === "best") {
      title = "4 · Is your pair better than every predicted pair?";
      body = "<p><span class='swatch A'></span>your pair, against the white candidates</p><ul class='keys'>" +
        li("y", "yes, mine beats them all") + li("n", "no") + "</ul>";
      stepText = "best vs all";
    } else if (step === "review") {
      title = "5 · Submit";
      const best = s.bestUnasked ? `not asked (${escapeHtml(s.bestUnasked)})` : (s.bestVsAll ? "yes" : "no");
      const counts = s.action === "fling" ? `${s.answers.length} comparisons, best vs all: ${best}` : "";
      body = `<p>${s.action}${s.points.length ? `, ${s.points.length} points` : ""}${counts ? ", " + counts : ""}` +
        `${s.reason ? ", reason: " + escapeHtml(s.reason) : ""}</p>` + (s.action === "fling" ? noComparisons() : "") +
        "<ul class='keys'>" + li("Enter", "submit and open the next sample") + "</ul>";
      stepText = "review";
    }
    $("step-title").textContent = title;
    $("step-body").innerHTML = body;
    $("progress-step").textContent = stepText;
  }

  // why a fling answer has no comparisons to judge (an untrained model: every pair unsafe)
  function noComparisons() {
    const note = s.sample.comparisons_note;
    return questions().length || !note ? "" : `<p class="muted no-comparisons">No comparison to judge: ${escapeHtml(note)}.</p>`;
  }

  function escapeHtml(text) {
    return text.replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
  }

  function showProgress(progress) {
    if (!progress) return;
    $("done-today").textContent = progress.done_today;
    $("queue").textContent = progress.queue;
  }

  async function next() {
    busy = true;
    clearInterval(heartbeat);
    s = null;
    message("");
    try {
      const leased = await post(cfg.urls.lease, cfg.view ? { view: cfg.view } : {});
      showProgress(leased.progress);
      if (leased.lease) {
        const sample = await api(`${cfg.urls.sample}?arrays=`, { headers: { "X-Lease-Token": leased.lease.token } });
        s = fresh(leased.lease, sample);
        const every = Math.max(5, leased.lease.lease_seconds / 3) * 1000;
        heartbeat = setInterval(() => post(cfg.urls.heartbeat, { token: s.lease.token })
          .catch((error) => message(`The lease was lost (${error.message}); press r for a new sample.`, true)), every);
      }
    } catch (error) {
      message(error.message, true);
    }
    busy = false;
    render();
    syncView();
    root.focus();
  }

  async function submit() {
    if (busy) return;
    busy = true;
    const annotation = {
      action: s.action,
      action_points: s.points,
      comparisons: s.answers,
      seconds_spent: (performance.now() - s.started) / 1000,
    };
    if (s.action === "invalid") annotation.invalid_reason = s.reason;
    if (s.action === "fling") annotation.best_vs_all = s.bestUnasked ? null : s.bestVsAll; // null: not asked
    try {
      const result = await post(cfg.urls.submit, { token: s.lease.token, idempotency_key: s.key, annotation });
      showProgress(result.progress);
      busy = false;
      await next();
    } catch (error) {
      busy = false;
      message(`Not saved: ${error.message}`, true);
    }
  }

  async function skip(reason) {
    if (busy || !s) return;
    busy = true;
    try { await post(cfg.urls.skip, { token: s.lease.token, reason }); } catch (error) { message(error.message, true); }
    busy = false;
    await next();
  }

  function answer(i, key) {
    const { q } = shownPairs(i);
    let label = LABELS[key];
    if (key === "1" || key === "2") {
      const aBetter = key === "1";
      const firstIsA = q.shown_first === "first";
      label = aBetter === firstIsA ? "first_better" : "second_better";
    }
    s.answers.push({ first: q.first, second: q.second, label, shown_first: q.shown_first, source: "ranking" });
    forward();
  }

  function onKey(event) {
    if (event.target && event.target.id === "reason") return; // typing the reason
    if (event.ctrlKey || event.metaKey || event.altKey) return;
    const key = event.key;
    if (!s) { if (key === "r") { event.preventDefault(); next(); } return; }
    if (busy) return;
    let handled = true;
    const step = s.step;
    if (step === "skip" && SKIP_REASONS[key]) skip(SKIP_REASONS[key]);
    else if (key === "s" && step !== "skip") { s.skipFrom = step; go("skip"); }
    else if (key === "Backspace" || key === "Escape") back();
    else if (key === "c" && cfg.view) { colourBy = colourBy === "rgb" ? "nocs" : "rgb"; syncView(); }
    else if (step === "action" && ACTIONS[key]) {
      s.action = ACTIONS[key];
      s.points = [];
      if (s.action === "invalid") { forward(); $("reason").value = s.reason; $("reason").focus(); } else forward();
    } else if (step === "points" && key === "a" && s.sample.suggested_points[s.action]) {
      s.points = s.sample.suggested_points[s.action].map((p) => p.slice());
      s.problems = []; // offered points are points the server accepts
      pointsDone();
    } else if (step === "points" && key === "u") {
      if (s.points.length) {
        s.points.pop();
        s.problems = s.problems.slice(0, s.points.length);
        s.refusal = null;
        render();
        syncView();
      } else back();
    } else if (step.startsWith("compare") && ["1", "2", "3", "4"].includes(key)) answer(Number(step.slice(7)), key);
    else if (step.startsWith("compare") && key === "v") {
      s.pairsShown = { both: "A", A: "B", B: "both" }[s.pairsShown]; // both -> A only -> B only -> both
      render();
      syncView();
    }
    else if (step === "best" && (key === "y" || key === "n")) { s.bestVsAll = key === "y"; forward(); }
    else if (step === "review" && key === "Enter") submit();
    else handled = false;
    if (handled) event.preventDefault();
  }

  $("reason-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const reason = $("reason").value.trim();
    if (!reason) { message("Say why the sample is invalid.", true); return; }
    s.reason = reason;
    message("");
    root.focus();
    forward();
  });
  $("reason").addEventListener("keydown", (event) => {
    if (event.key === "Escape") { event.preventDefault(); root.focus(); back(); }
  });
  document.addEventListener("keydown", onKey);
  // give the sample back when the page closes: a beacon outlives the page, but it sends no
  // headers, so the CSRF token goes in the form with the lease token (POST /annotate/release)
  window.addEventListener("pagehide", () => {
    if (s) navigator.sendBeacon(cfg.urls.release, new URLSearchParams({ csrf_token: csrf, token: s.lease.token }));
  });

  next();
  if (cfg.view) watchView();
})();
