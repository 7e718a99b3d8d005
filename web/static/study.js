/* The participant's study page: labelling pairs, the goal question, the end of a session and the waiting page.
 *
 * What to show comes from GET /api/me/next; answers go to POST /api/me/labels, decisions to POST /api/me/decision.
 * - Prefetch: /api/me/next also returns next_query; both of its clips are downloaded and decoded into hidden video
 *   elements while the participant looks at the current pair, so after the answer is acknowledged the next pair is
 *   swapped in at once.
 * - One label per pair: auto-repeated keys (event.repeat) and keys not released since their last press are ignored,
 *   the page is locked from an answer until the server's acknowledgement, and a pair once acknowledged is never sent
 *   again (the server also stores a repeated identical label only once).
 * - Response time: milliseconds from the moment both clips of the pair are ready and shown to the key press.
 * No build step and no dependencies.
 */
(() => {
  "use strict";

  const cfg = JSON.parse(document.getElementById("study-config").textContent);
  const allowed = new Set(cfg.allowed_answers);
  const $ = (id) => document.getElementById(id);
  const body = document.body;
  const CLIP_TIMEOUT_MS = 30000;
  const POLL_MS = 3000; // the waiting page asks again this often, give or take POLL_JITTER (spreads many pages out)
  const POLL_JITTER = 0.3;
  const pollDelay = () => POLL_MS * (1 - POLL_JITTER + 2 * POLL_JITTER * Math.random());
  const LOOK_AHEAD_MS = 700; // while the next pair is still being uploaded, ask again this often to prefetch it
  const END_KEY_GUARD_MS = 400; // keys on the end-of-session screen count only once it has been visible this long

  // ------------------------------------------------------------------ talking to the server

  class ApiError extends Error {
    constructor(status, message) {
      super(message);
      this.status = status;
    }
  }

  function describe(status, data) {
    const d = data && data.detail;
    if (typeof d === "string" && d) return d;
    if (Array.isArray(d)) return d.map((e) => (e && e.msg) || JSON.stringify(e)).join("; ");
    if (status === 401) return "no participant session";
    if (status >= 500) return `the server had a problem (error ${status}); please try again in a moment`;
    return `the server refused the request (error ${status})`;
  }

  async function api(method, path, payload) {
    let r;
    try {
      r = await fetch(path, {
        method,
        credentials: "same-origin",
        cache: "no-store",
        headers: payload === undefined ? {} : { "Content-Type": "application/json" },
        body: payload === undefined ? undefined : JSON.stringify(payload),
      });
    } catch (e) {
      throw new ApiError(0, "the study server cannot be reached; please check your internet connection");
    }
    let data = null;
    try {
      data = await r.json();
    } catch (e) {
      /* not JSON: described by its status */
    }
    if (!r.ok) throw new ApiError(r.status, describe(r.status, data));
    return data;
  }

  // ------------------------------------------------------------------ messages in words

  function sentence(s) {
    s = String(s || "unknown problem");
    s = s[0].toUpperCase() + s.slice(1);
    return /[.!?]$/.test(s) ? s : s + ".";
  }

  function showNotice(err, retry) {
    let text = err instanceof Error ? err.message : String(err);
    if (err && err.status === 401) text = "your session was not found (it may have expired, or cookies are blocked); please open your study link again";
    if (err && err.status === 403) text = "please give your consent first: reload this page";
    $("notice-text").textContent = sentence(text);
    const b = $("notice-retry");
    b.hidden = !retry;
    b.onclick = retry ? () => { hideNotice(); retry(); } : null;
    $("notice").hidden = false;
  }

  function hideNotice() {
    $("notice").hidden = true;
  }

  window.addEventListener("error", (e) => showNotice(`the page had a problem (${e.message}); please reload it`));
  window.addEventListener("unhandledrejection", (e) => {
    const r = e.reason;
    showNotice(r instanceof Error ? r : `the page had a problem (${r}); please reload it`, refresh);
  });

  // ------------------------------------------------------------------ clips: downloaded once, decoded ahead

  const clipUrls = new Map(); // sha -> Promise<object URL>
  // sha -> the signed URL a view gave for it: served without a cookie check or a database lookup (once it has
  // expired the server asks for the cookie instead); a clip no view signed is fetched by its plain path
  const signedUrls = new Map();

  /** Remember the signed URLs of the clips view ``v`` names. */
  function learnUrls(v) {
    for (const q of [v.query, v.next_query]) {
      if (!q) continue;
      if (q.left_url) signedUrls.set(q.left_clip, q.left_url);
      if (q.right_url) signedUrls.set(q.right_clip, q.right_url);
    }
    (v.behaviour_clips || []).forEach((sha, i) => {
      const u = (v.behaviour_urls || [])[i];
      if (u) signedUrls.set(sha, u);
    });
  }

  function clipUrl(sha) {
    let p = clipUrls.get(sha);
    if (!p) {
      p = fetch(signedUrls.get(sha) || `/api/clips/${sha}.mp4`, { credentials: "same-origin" })
        .catch(() => {
          throw new ApiError(0, "a video could not be downloaded; please check your internet connection");
        })
        .then(async (r) => {
          if (!r.ok) throw new ApiError(r.status, r.status === 404 ? "a video of this pair is not available" : describe(r.status, null));
          return URL.createObjectURL(await r.blob());
        });
      p.catch(() => clipUrls.delete(sha));
      clipUrls.set(sha, p);
    }
    return p;
  }

  /** A muted, looping, inline video of clip ``sha``, resolved once its first frame is decoded. */
  async function videoFor(sha) {
    const url = await clipUrl(sha);
    return new Promise((resolve, reject) => {
      const v = document.createElement("video");
      v.muted = true;
      v.defaultMuted = true;
      v.loop = true;
      v.playsInline = true;
      v.preload = "auto";
      v.setAttribute("muted", "");
      v.setAttribute("playsinline", "");
      v.dataset.clip = sha;
      const timer = setTimeout(() => fail("a video took too long to load"), CLIP_TIMEOUT_MS);
      const done = () => {
        clearTimeout(timer);
        v.removeEventListener("error", onError);
        resolve(v);
      };
      const fail = (msg) => {
        clearTimeout(timer);
        v.removeEventListener("loadeddata", done);
        v.remove();
        reject(new ApiError(0, msg));
      };
      const onError = () => fail("a video could not be played by this browser");
      v.addEventListener("loadeddata", done, { once: true });
      v.addEventListener("error", onError, { once: true });
      v.src = url;
      $("prefetch").appendChild(v);
      v.load();
    });
  }

  const pairs = new Map(); // qkey(q) -> {q, promise, pair}
  /** A pair's key: its query id (a control pair's view is any pair's, with an id of the same space). */
  const qkey = (q) => String(q.query_id);

  /** Start (or join) loading both clips of query ``q``. */
  function loadPair(q) {
    let e = pairs.get(qkey(q));
    if (!e) {
      e = { q, pair: null, promise: null };
      e.promise = Promise.all([videoFor(q.left_clip), videoFor(q.right_clip)]).then(([left, right]) => {
        e.pair = { q, left, right };
        if (pairs.get(qkey(q)) !== e) { left.remove(); right.remove(); } // pruned meanwhile
        return e.pair;
      });
      e.promise.catch(() => pairs.delete(qkey(q)));
      pairs.set(qkey(q), e);
    }
    return e;
  }

  /** Forget every pair and clip not in use (so a long study does not pile up videos in memory). */
  function prune(keepIds, keepShas) {
    for (const [id, e] of pairs) {
      if (keepIds.has(id)) continue;
      pairs.delete(id);
      if (!e.pair) continue;
      for (const v of [e.pair.left, e.pair.right]) {
        if (v.isConnected && v.parentElement.id !== "prefetch") continue; // on screen
        v.remove();
        v.removeAttribute("src"); // let the browser free the decoder
        v.load();
      }
    }
    for (const [id, e] of pairs) if (keepIds.has(id)) { keepShas.add(e.q.left_clip); keepShas.add(e.q.right_clip); }
    for (const [sha, p] of clipUrls) {
      if (keepShas.has(sha)) continue;
      clipUrls.delete(sha);
      signedUrls.delete(sha);
      p.then((u) => setTimeout(() => URL.revokeObjectURL(u), 5000), () => {});
    }
  }

  // ------------------------------------------------------------------ screens

  let screen = "loading";
  let screenSince = performance.now();
  let view = null; // the last NextView from the server
  let cur = null; // the pair on screen: {q, left, right, shownAt, choice, rt}
  let busy = false; // an answer or a decision is on its way: nothing else is sent until it is acknowledged
  let epoch = 0; // bumped by every answer, so a view fetched before it is not rendered after it
  let labelsGiven = 0;
  let lastSession = null;
  let lookAhead = null;
  const sent = new Set(); // query ids whose label the server acknowledged
  const behaviourShas = new Set();
  window.prefstudy = { timings: [] }; // measurements for tests: the swap to each next pair

  function setScreen(name) {
    if (screen !== name) screenSince = performance.now();
    screen = name;
    body.dataset.screen = name;
    for (const s of document.querySelectorAll("section.screen")) s.hidden = s.id !== `screen-${name}`;
    if (name !== "wait") stopPolling();
  }

  function plural(n, word) {
    return `${n} ${word}${n === 1 ? "" : "s"}`;
  }

  function render(v) {
    view = v;
    learnUrls(v);
    if (typeof v.labels_given === "number") labelsGiven = v.labels_given;
    switch (v.state) {
      case "query":
        return showQuery(v);
      case "session_end":
        return showEnd(v);
      case "waiting":
      case "preparing":
        return showWaiting(v);
      case "finished":
        busy = true;
        location.replace(cfg.page_url); // the server shows the completion page
        return undefined;
      default:
        showNotice(`the page does not know the state "${v.state}"; please reload it`);
        return undefined;
    }
  }

  async function refresh() {
    const mine = epoch;
    let v;
    try {
      v = await api("GET", "/api/me/next");
    } catch (err) {
      showNotice(err, refresh);
      return;
    }
    if (mine !== epoch) return; // an answer was sent meanwhile: its own refresh follows
    hideNotice();
    await render(v);
  }

  // ---- labelling

  function setCounts(q) {
    $("pair-pos").textContent = `Pair ${q.position + 1} of ${q.session_size} in this session`;
    $("labels-given").textContent = `${plural(labelsGiven, "answer")} given so far`;
  }

  function setStatus(text) {
    $("label-status").textContent = text;
  }

  function markChosen(choice) {
    for (const b of document.querySelectorAll("#screen-label [data-choice]")) b.classList.toggle("chosen", b.dataset.choice === choice);
    $("clip-left").classList.toggle("chosen", choice === "left");
    $("clip-right").classList.toggle("chosen", choice === "right");
  }

  function hideGoal() {
    $("goal").hidden = true;
    $("more-answers").hidden = false;
    $("question").hidden = false;
  }

  /** Put a loaded pair on screen and start both clips together; its response time counts from now. */
  function display(pair) {
    hideGoal();
    markChosen(null);
    setStatus("");
    $("frame-left").replaceChildren(pair.left);
    $("frame-right").replaceChildren(pair.right);
    for (const v of [pair.left, pair.right]) {
      v.currentTime = 0;
      v.play().catch(() => {}); // muted autoplay is allowed; if not, the Replay button starts them
    }
    setPaused(false);
    const watched = !cfg.watch_before_answer;
    cur = {
      q: pair.q, left: pair.left, right: pair.right, shownAt: performance.now(), choice: null, rt: null,
      watched: { left: watched, right: watched },
    };
    if (cfg.watch_before_answer) watchOnce(pair);
    timeSession(pair.q.session_index);
    lastSession = pair.q.session_index;
    body.dataset.queryId = qkey(pair.q);
    body.dataset.ready = "true";
    setCounts(pair.q);
    requestAnimationFrame(() => {
      if (cur && cur.q === pair.q) cur.shownAt = performance.now(); // painted
    });
  }

  /** Watching before answering (the study's watch_before_answer): each clip plays through once, without looping,
   * before it loops on; an answer key counts only once both have ended once (the hint says so). */
  function watchOnce(pair) {
    const c = cur;
    setWatchHint(false);
    for (const [side, v] of [["left", pair.left], ["right", pair.right]]) {
      v.loop = false;
      v.onended = () => {
        if (cur !== c) return;
        c.watched[side] = true;
        v.onended = null;
        v.loop = true;
        v.play().catch(() => {});
        if (c.watched.left && c.watched.right) setWatchHint(true);
      };
    }
  }

  function setWatchHint(done) {
    const h = $("watch-hint");
    h.hidden = false;
    h.classList.remove("nudge");
    h.textContent = done ? cfg.wording.watch_done : cfg.wording.watch_hint;
    body.dataset.watched = done ? "true" : "false";
  }

  /** An answer key before both clips played through: ignored, and the hint stands out. */
  function nudgeWatch() {
    const h = $("watch-hint");
    h.hidden = false;
    h.textContent = cfg.wording.watch_hint;
    h.classList.remove("nudge");
    void h.offsetWidth; // restart the highlight
    h.classList.add("nudge");
    body.dataset.nudged = String(Number(body.dataset.nudged || "0") + 1);
  }

  // ---- time on page per session (the sessions export's page_ms): visible time while the session's pairs are shown

  let timedSession = null;
  let visibleMs = 0;
  let visibleSince = null;

  function pageMs() {
    return visibleMs + (visibleSince !== null ? performance.now() - visibleSince : 0);
  }

  function reportTime() {
    if (timedSession === null) return;
    const payload = JSON.stringify({ session_index: timedSession, ms: Math.round(pageMs()) });
    fetch("/api/me/page-time", {
      method: "POST", credentials: "same-origin", keepalive: true, headers: { "content-type": "application/json" }, body: payload,
    }).catch(() => {});
  }

  function timeSession(index) {
    if (timedSession === index) return;
    reportTime();
    timedSession = index;
    visibleMs = 0;
    visibleSince = document.visibilityState === "visible" ? performance.now() : null;
  }

  function stopTiming() {
    reportTime();
    timedSession = null;
    visibleSince = null;
  }

  document.addEventListener("visibilitychange", () => {
    if (timedSession === null) return;
    if (document.visibilityState === "visible") {
      visibleSince = performance.now();
    } else {
      if (visibleSince !== null) visibleMs += performance.now() - visibleSince;
      visibleSince = null;
      reportTime();
    }
  });
  window.addEventListener("pagehide", reportTime);

  async function showQuery(v) {
    setScreen("label");
    const q = v.query;
    if (!cur || qkey(cur.q) !== qkey(q) || !$("frame-left").contains(cur.left)) {
      cur = null;
      body.dataset.ready = "false";
      const e = loadPair(q);
      if (!e.pair) {
        $("frame-left").replaceChildren(loadingNote());
        $("frame-right").replaceChildren(loadingNote());
        setCounts(q);
      }
      let pair;
      try {
        pair = await e.promise;
      } catch (err) {
        showNotice(err, refresh);
        return;
      }
      if (view !== v) return; // something newer is being shown
      display(pair);
    } else {
      cur.q = q;
      setCounts(q);
    }
    busy = false;
    clearTimeout(lookAhead);
    if (!v.next_query && !q.ask_goal) lookAhead = setTimeout(() => { if (!busy && view === v) refresh(); }, LOOK_AHEAD_MS);
    const keep = new Set([qkey(q)]);
    if (v.next_query) {
      keep.add(qkey(v.next_query));
      const nextId = qkey(v.next_query);
      loadPair(v.next_query).promise
        .then(() => { if (view === v) body.dataset.prefetched = nextId; }) // the next pair is ready to show
        .catch(() => {}); // prefetch; a failure shows when it is needed
    }
    prune(keep, new Set(behaviourShas));
  }

  function loadingNote() {
    const p = document.createElement("p");
    p.className = "loading";
    p.textContent = "Loading the video…";
    return p;
  }

  function choose(choice) {
    if (screen !== "label" || !cur || busy || !allowed.has(choice) || sent.has(qkey(cur.q))) return;
    if (cfg.watch_before_answer && !(cur.watched.left && cur.watched.right)) {
      nudgeWatch(); // the key does not count yet: both clips play through once first
      return;
    }
    const rt = Math.max(1, Math.round(performance.now() - cur.shownAt));
    if (cur.q.ask_goal && (choice === "left" || choice === "right")) {
      cur.choice = choice;
      cur.rt = rt;
      markChosen(choice);
      $("goal-side").textContent = choice;
      $("question").hidden = true;
      $("more-answers").hidden = true;
      $("goal").hidden = false;
      setStatus(`You chose the ${choice} video. Now answer the question below.`);
      return;
    }
    send(choice, rt, null);
  }

  function answerGoal(goal) {
    if (screen !== "label" || !cur || busy || !cur.choice || $("goal").hidden) return;
    send(cur.choice, cur.rt, goal);
  }

  function takeBack() {
    if (screen !== "label" || !cur || busy || $("goal").hidden) return;
    cur.choice = null;
    markChosen(null);
    hideGoal();
    setStatus("");
  }

  const WORDS = { left: "the left video", right: "the right video", equal: "equally good", cant_tell: "can't tell" };

  async function send(choice, rt, goal) {
    busy = true;
    epoch += 1;
    const q = cur.q;
    const keyAt = performance.now();
    markChosen(choice);
    setStatus(`Your answer: ${WORDS[choice]}. Saving…`);
    let ack;
    try {
      ack = await api("POST", "/api/me/labels", {
        query_id: q.query_id, choice, response_ms: rt, goal_answer: goal,
        definition_hash: cfg.definition_hash || undefined, // the wording this page showed
      });
    } catch (err) {
      busy = false;
      if (err.status === 409 || err.status === 404) {
        // answered in another tab, or the study ended: show what the server says is next
        showNotice(`${err.message}; showing what comes next`);
        await refresh();
        return;
      }
      markChosen(null);
      setStatus("");
      showNotice(`your answer was not saved: ${err.message}. Press Try again, or answer again`, () => send(choice, rt, goal));
      return;
    }
    sent.add(qkey(q));
    hideNotice();
    if (!ack.duplicate) labelsGiven += 1; // the next view says the server's count
    const ackAt = performance.now();
    const nq = view && view.query && qkey(view.query) === qkey(q) ? view.next_query : null;
    const e = !q.ask_goal && nq ? pairs.get(qkey(nq)) : null;
    if (e) {
      const prefetched = Boolean(e.pair);
      let pair = null;
      try {
        pair = await e.promise;
      } catch (err) {
        /* fall back to a plain refresh */
      }
      if (pair) {
        display(pair);
        window.prefstudy.timings.push({
          query_id: nq.query_id, prefetched, key_to_shown_ms: performance.now() - keyAt, ack_to_shown_ms: performance.now() - ackAt,
        });
        busy = false;
        refresh(); // reconcile with the server and prefetch the pair after this one
        return;
      }
    }
    await refresh();
  }

  function replay() {
    if (screen === "label" && cur) {
      for (const v of [cur.left, cur.right]) { v.currentTime = 0; v.play().catch(() => {}); }
      setPaused(false);
    } else if (screen === "end") {
      for (const v of $("behaviour").querySelectorAll("video")) { v.currentTime = 0; v.play().catch(() => {}); }
    }
  }

  let paused = false;
  function setPaused(p) {
    paused = p;
    $("btn-pause").querySelector("span").textContent = p ? "Play" : "Pause";
  }

  function togglePause() {
    if (screen !== "label" || !cur) return;
    for (const v of [cur.left, cur.right]) { if (paused) v.play().catch(() => {}); else v.pause(); }
    setPaused(!paused);
  }

  // ---- end of a session

  async function showEnd(v) {
    stopTiming();
    setScreen("end");
    busy = false;
    const n = lastSession === null ? "" : ` ${lastSession + 1}`;
    $("end-title").textContent = `Session${n} done: this is what the robot does now`;
    $("end-text").textContent = `You have given ${plural(labelsGiven, "answer")} so far. These videos show the robot's most recent behaviour.`;
    const box = $("behaviour");
    const shas = (v.behaviour_clips || []).slice(0, 4);
    if (box.dataset.clips !== shas.join(",")) {
      box.dataset.clips = shas.join(",");
      behaviourShas.clear();
      shas.forEach((s) => behaviourShas.add(s));
      if (!shas.length) {
        box.replaceChildren(Object.assign(document.createElement("p"), { className: "hint", textContent: "No recording of the robot's recent behaviour is available for this session." }));
      } else {
        box.replaceChildren(...shas.map((sha, i) => {
          const f = document.createElement("figure");
          f.className = "clip";
          const frame = document.createElement("div");
          frame.className = "frame";
          frame.appendChild(loadingNote());
          const cap = document.createElement("figcaption");
          cap.textContent = `Recent behaviour ${i + 1}`;
          f.append(frame, cap);
          videoFor(sha).then((vid) => { frame.replaceChildren(vid); vid.play().catch(() => {}); }, (err) => {
            frame.replaceChildren(Object.assign(document.createElement("p"), { className: "alert", textContent: sentence(err.message) }));
          });
          return f;
        }));
      }
    }
    $("btn-continue").focus();
  }

  async function decide(decision) {
    if (screen !== "end" || busy) return;
    busy = true;
    const buttons = document.querySelectorAll("[data-decision]");
    buttons.forEach((b) => { b.disabled = true; b.classList.toggle("chosen", b.dataset.decision === decision); });
    let v;
    try {
      v = await api("POST", "/api/me/decision", { decision });
    } catch (err) {
      busy = false;
      if (err.status === 409) {
        await refresh();
      } else {
        showNotice(err, () => decide(decision));
      }
      return;
    } finally {
      buttons.forEach((b) => { b.disabled = false; b.classList.remove("chosen"); });
    }
    busy = false;
    hideNotice();
    render(v);
  }

  // ---- waiting while the robot trains

  const PHASES = {
    queued: "Waiting for a free computer to start the robot's training…",
    starting: "Starting the robot's training…",
    exploring: "The robot is trying things out on its own…",
    pretraining: "The robot is getting to know its surroundings…",
    training: "It is practising the task with what it has learned from you…",
    "preparing queries": "Preparing the next pairs of videos…",
    "waiting for labels": "The robot has caught up with you and is waiting for your answers…",
  };
  let pollTimer = null;
  let waitingSince = null;
  let pollFailures = 0;

  function stopPolling() {
    if (pollTimer) clearTimeout(pollTimer);
    pollTimer = null;
    waitingSince = null;
  }

  function duration(s) {
    if (s < 10) return "a few seconds";
    if (s < 50) return `about ${Math.round(s / 10) * 10} seconds`;
    if (s < 90) return "about a minute";
    if (s < 3600) return `about ${Math.round(s / 60)} minutes`;
    return `about ${(s / 3600).toFixed(1)} hours`;
  }

  function showWaiting(v) {
    const first = screen !== "wait";
    setScreen("wait");
    busy = false;
    if (waitingSince === null) waitingSince = performance.now();
    const p = v.progress || {};
    $("wait-title").textContent = v.state === "preparing" ? "The next pair is almost ready"
      : labelsGiven === 0 ? "The robot is getting ready" : "The robot is learning from your answers";
    $("wait-phase").textContent = v.state === "preparing" ? PHASES["preparing queries"]
      : typeof p.queue_place === "number" ? (p.queue_place === 1 ? "You are next in line for a free computer to train your robot."
        : `You are number ${p.queue_place} in line for a free computer to train your robot.`)
      : PHASES[p.phase] || `The robot is busy (${p.phase || "working"})…`;
    const meter = $("meter");
    if (typeof p.fraction === "number") {
      const pct = Math.max(0, Math.min(100, Math.round(p.fraction * 100)));
      meter.classList.remove("indeterminate");
      meter.setAttribute("aria-valuenow", String(pct));
      $("meter-fill").style.width = `${pct}%`;
      $("meter-text").textContent = `Training progress: ${pct}%` + (p.total_steps ? ` (step ${p.step.toLocaleString()} of ${p.total_steps.toLocaleString()})` : "");
    } else {
      meter.classList.add("indeterminate");
      meter.removeAttribute("aria-valuenow");
      $("meter-fill").style.width = "";
      $("meter-text").textContent = "Training progress: starting";
    }
    const eta = v.state === "preparing" ? 5 : typeof p.queue_place === "number" ? p.queue_eta_s : p.next_session_in_s;
    $("wait-eta").textContent = typeof eta === "number" ? `in ${duration(eta)}` : "as soon as possible";
    $("wait-feedback").textContent = cfg.feedback_budget ? `${p.feedback_used || 0} of at most ${cfg.feedback_budget}` : String(p.feedback_used || 0);
    const el = Math.round((performance.now() - waitingSince) / 1000);
    $("wait-elapsed").textContent = `${Math.floor(el / 60)}:${String(el % 60).padStart(2, "0")}`;
    if (first) $("wait-title").focus();
    if (pollTimer) clearTimeout(pollTimer);
    pollTimer = setTimeout(poll, pollDelay());
  }

  async function poll() {
    pollTimer = null;
    let v;
    try {
      v = await api("GET", "/api/me/next");
    } catch (err) {
      pollFailures += 1;
      showNotice(`${err.message}; trying again…`);
      if (screen === "wait") pollTimer = setTimeout(poll, Math.min(pollDelay() * 2 ** pollFailures, 10000));
      return;
    }
    pollFailures = 0;
    hideNotice();
    if (screen === "wait") render(v);
  }

  // ------------------------------------------------------------------ keyboard and buttons

  const down = new Set(); // keys pressed and not yet released

  function keyOf(e) {
    return e.code || e.key;
  }

  document.addEventListener("keyup", (e) => down.delete(keyOf(e)));
  window.addEventListener("blur", () => down.clear());

  document.addEventListener("keydown", (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    const t = e.target;
    if (t && (t.isContentEditable || /^(INPUT|TEXTAREA|SELECT)$/.test(t.tagName))) return;
    if (e.repeat) { // a held key: never a second answer (this also stops a held Enter from re-pressing a button)
      e.preventDefault();
      return;
    }
    const id = keyOf(e);
    if (down.has(id)) return; // not released since its last press
    down.add(id);
    const key = e.key || "";
    const k = key.length === 1 ? key.toLowerCase() : key;
    const onButton = t && t.tagName === "BUTTON";
    if (screen === "label") {
      const goalOpen = !$("goal").hidden;
      const act = {
        ArrowLeft: () => choose("left"),
        ArrowRight: () => choose("right"),
        ArrowDown: () => !goalOpen && choose("equal"),
        e: () => !goalOpen && choose("equal"),
        ArrowUp: () => !goalOpen && choose("cant_tell"),
        c: () => !goalOpen && choose("cant_tell"),
        1: () => answerGoal("close"),
        2: () => answerGoal("far"),
        Escape: takeBack,
        r: replay,
        " ": () => !onButton && togglePause(),
      }[k];
      if (act && !(k === " " && onButton)) {
        e.preventDefault();
        act();
      }
    } else if (screen === "end") {
      const d = { c: "continue", t: "complete", s: "stop" }[k];
      if (d) {
        e.preventDefault();
        if (performance.now() - screenSince >= END_KEY_GUARD_MS) decide(d);
      } else if (k === "r") {
        replay();
      }
    }
  });

  for (const b of document.querySelectorAll("#screen-label [data-choice]")) b.addEventListener("click", () => choose(b.dataset.choice));
  for (const b of document.querySelectorAll("[data-goal]")) b.addEventListener("click", () => answerGoal(b.dataset.goal));
  for (const b of document.querySelectorAll("[data-decision]")) b.addEventListener("click", () => decide(b.dataset.decision));
  $("btn-replay").addEventListener("click", replay);
  $("btn-pause").addEventListener("click", togglePause);

  // another tab may have moved on: catch up when this one comes back into view
  document.addEventListener("visibilitychange", () => {
    if (document.visibilityState === "visible" && !busy && (screen === "label" || screen === "end")) refresh();
  });

  // ---- the comprehension check (the study's comprehension): one question after the instructions, before any pair

  function showCheck() {
    setScreen("check");
    const box = $("check-options");
    box.replaceChildren(...cfg.comprehension.options.map((text) => {
      const b = document.createElement("button");
      b.type = "button";
      b.className = "choice";
      b.textContent = text;
      b.addEventListener("click", () => answerCheck(text));
      return b;
    }));
    $("check-title").focus();
  }

  async function answerCheck(answer) {
    if (busy) return;
    busy = true;
    let res;
    try {
      res = await api("POST", "/api/me/comprehension", { answer });
    } catch (err) {
      busy = false;
      showNotice(err, () => answerCheck(answer));
      return;
    }
    if (res.passed) {
      busy = false;
      cfg.comprehension = null;
      refresh();
    } else {
      busy = true;
      location.replace(cfg.page_url); // screened out: the end page sends them back with that outcome's code
    }
  }

  if (cfg.comprehension) showCheck();
  else refresh();
})();
