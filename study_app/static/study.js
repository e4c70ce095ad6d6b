/* The participant's side of the study: talks to /s/<slug>/api.
 *
 * The server decides everything (order, layout, what comes next); this
 * script shows the current page, measures the response time from the moment
 * all of its images are visible, and sends each answer with a client id.
 * An answer not yet acknowledged is kept in localStorage and re-sent (with
 * back-off) until the server acknowledges it, across reloads.
 */
(function () {
  "use strict";

  var root = document.getElementById("study");
  var API = root.dataset.api;
  var DONE = root.dataset.done;
  var LABELS = JSON.parse(root.dataset.likertLabels);
  var TEXTS = JSON.parse(root.dataset.texts || "{}");   // the study file's [texts], with {n}
  var PARTS = Number(root.dataset.parts || 2);
  var PENDING_KEY = "caristudy:" + root.dataset.slug + ":pending";
  var LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZ";
  var ORDINALS = ["1st", "2nd", "3rd", "4th", "5th", "6th", "7th", "8th", "9th", "10th"];
  var MAX_DELAY_MS = 8000;

  var sections = ["demographics", "instructions", "ranking", "likert", "loading"];
  if (el("pairwise")) { sections.push("pairwise"); }
  var current = null; // {trial, t0}

  function el(id) { return document.getElementById(id); }
  function show(id, on) { el(id).hidden = !on; }
  function hideAll() { sections.forEach(function (s) { show(s, false); }); }
  function sleep(ms) { return new Promise(function (r) { setTimeout(r, ms); }); }
  function frame() { return new Promise(function (r) { requestAnimationFrame(function () { r(); }); }); }
  function announce(text) { el("sr-live").textContent = text; }
  /* The study file's text for `key` with {n} filled in, or null (then the page's default). */
  function studyText(key, n) { return TEXTS[key] ? TEXTS[key].split("{n}").join(String(n)) : null; }

  function newId() {
    if (window.crypto && crypto.randomUUID) { return crypto.randomUUID(); }
    var b = new Uint8Array(16);
    crypto.getRandomValues(b);
    return Array.prototype.map.call(b, function (x) { return ("0" + x.toString(16)).slice(-2); }).join("");
  }

  function showError(message) {
    var box = el("error");
    box.textContent = message;
    box.hidden = !message;
  }

  /* One request, retried with back-off while the network or server fails.
   * Resolves with {status, data} for any HTTP answer below 500 (but 429). */
  async function send(method, path, body) {
    var delay = 500;
    for (;;) {
      try {
        var res = await fetch(API + path, {
          method: method, credentials: "same-origin",
          headers: body ? { "Content-Type": "application/json" } : {},
          body: body ? JSON.stringify(body) : undefined
        });
        if (res.status < 500 && res.status !== 429) {
          show("offline", false);
          var data = null;
          try { data = await res.json(); } catch (e) { data = { error: "unreadable reply" }; }
          return { status: res.status, data: data };
        }
      } catch (e) { /* offline or server down: retry below */ }
      show("offline", true);
      await sleep(delay);
      delay = Math.min(MAX_DELAY_MS, delay * 2);
    }
  }

  function savePending(p) { try { localStorage.setItem(PENDING_KEY, JSON.stringify(p)); } catch (e) {} }
  function loadPending() { try { return JSON.parse(localStorage.getItem(PENDING_KEY)); } catch (e) { return null; } }
  function clearPending() { try { localStorage.removeItem(PENDING_KEY); } catch (e) {} }

  /* Send an answer (kept until acknowledged) and move on to what the server says is next. */
  async function post(path, body) {
    savePending({ path: path, body: body });
    var res = await send("POST", path, body);
    clearPending();
    if (res.status === 409 || res.status === 401 || res.status === 403) {
      // already answered elsewhere (another tab, a retry) or out of order: resynchronise
      return refresh();
    }
    if (res.status >= 400) {
      showError("The server refused this answer: " + (res.data && res.data.error));
      return;
    }
    showError("");
    render(res.data.next);
  }

  async function refresh() {
    var res = await send("GET", "/state");
    if (res.status === 401 || res.status === 403) { location.href = DONE; return; }
    render(res.data);
  }

  function loadImage(url) {
    return new Promise(function (resolve, reject) {
      var img = new Image();
      img.onload = function () { (img.decode ? img.decode() : Promise.resolve()).then(resolve, resolve); };
      img.onerror = function () { reject(new Error("image " + url + " did not load")); };
      img.src = url;
    });
  }

  async function loadAll(urls) {
    for (var attempt = 0; ; attempt++) {
      try { await Promise.all(urls.map(loadImage)); show("offline", false); return; }
      catch (e) { show("offline", true); await sleep(Math.min(MAX_DELAY_MS, 500 * Math.pow(2, attempt))); }
    }
  }

  function preload(urls) { (urls || []).forEach(function (u) { var i = new Image(); i.src = u; }); }

  function setWhere(st) {
    var t = st.trial;
    var text = "";
    if (t && t.part === 0) { text = "Practice"; }
    else if (t && t.part === 1) { text = "Part 1 of " + PARTS + " \u00b7 trial " + t.number + " of " + t.of; }
    else if (t && t.part === 2) { text = "Part 2 of " + PARTS + " \u00b7 set " + t.number + " of " + t.of; }
    el("where").textContent = text;
    el("progress-bar").style.width = (100 * st.answered / Math.max(1, st.total)).toFixed(1) + "%";
  }

  /* Reveal a trial once every image in it is decoded; the clock starts at the next frame. */
  async function reveal(section, trial) {
    var imgs = Array.prototype.slice.call(el(section).querySelectorAll("img"));
    await Promise.all(imgs.map(function (i) { return i.decode ? i.decode().catch(function () {}) : null; }));
    show("loading", false);
    show(section, true);
    await frame();
    await frame();
    current = { trial: trial, t0: performance.now() };
    var first = el(section).querySelector(".card, input");
    el("main").focus({ preventScroll: true });
    if (first) { window.scrollTo(0, 0); }
  }

  function elapsed() { return Math.max(0, Math.round(performance.now() - current.t0)); }

  function render(st) {
    hideAll();
    showError("");
    setWhere(st);
    if (st.phase === "demographics") { show("demographics", true); el("age").focus(); return; }
    if (st.phase === "practice" || st.phase === "ranking") { showRanking(st); }
    else if (st.phase === "likert") { showLikert(st); }
    else if (st.phase === "pairwise" && pairwise) { pairwise.show(st); }
    else { location.href = DONE; return; }
    preload(st.next_images);
  }

  /* ----------------------------------------------------------- demographics */
  el("demographics-form").addEventListener("submit", function (ev) {
    ev.preventDefault();
    var ageText = el("age").value.trim();
    var age = ageText === "" ? null : Number(ageText);
    if (age !== null && (!Number.isInteger(age) || age < 18 || age > 120)) {
      el("demographics-error").textContent = "Please give an age between 18 and 120, or leave it empty.";
      el("demographics-error").hidden = false;
      el("age").focus();
      return;
    }
    el("demographics-error").hidden = true;
    post("/demographics", { age: age, gender: el("gender").value || null });
  });
  el("demographics-skip").addEventListener("click", function () {
    post("/demographics", { age: null, gender: null });
  });

  /* ---------------------------------------------------------------- ranking */
  var sortables = [];
  var selected = null;

  function cardRank(card) {
    var slot = card.parentElement;
    return slot && slot.classList.contains("slot-drop") ? Number(slot.dataset.rank) : null;
  }

  function rankName(r, n) {
    return ORDINALS[r - 1] + (r === 1 ? " (best)" : r === n ? " (worst)" : "");
  }

  function poolSort() {
    var pool = el("pool");
    Array.prototype.slice.call(pool.children)
      .sort(function (a, b) { return a.dataset.position - b.dataset.position; })
      .forEach(function (c) { pool.appendChild(c); });
  }

  function updateRanking() {
    var cards = Array.prototype.slice.call(document.querySelectorAll("#ranking .card"));
    var n = cards.length, done = 0;
    cards.forEach(function (card) {
      var r = cardRank(card);
      var name = "Caricature " + card.dataset.letter;
      card.setAttribute("aria-label", name + (r ? ", ranked " + rankName(r, n) : ", not ranked yet"));
      Array.prototype.forEach.call(card.querySelectorAll(".rank-buttons button"), function (b) {
        b.setAttribute("aria-pressed", String(Number(b.dataset.rank) === r));
      });
      if (r) { done++; }
    });
    Array.prototype.forEach.call(document.querySelectorAll("#slots .slot-drop"), function (drop) {
      var c = drop.querySelector(".card");
      drop.classList.toggle("filled", !!c);
      drop.setAttribute("aria-label", "Rank " + rankName(Number(drop.dataset.rank), n) + ": " +
        (c ? "caricature " + c.dataset.letter : "empty"));
    });
    poolSort();
    el("pool").classList.toggle("empty", el("pool").children.length === 0);
    el("ranking-submit").disabled = done !== n;
    el("ranking-hint").textContent = done === n ? "All ranked \u2014 press Next when you are happy."
      : done + " of " + n + " ranked: give every caricature its own rank to continue.";
  }

  /* Put a card at a rank (null = back to the pool); a card already there swaps places. */
  function assign(card, rank, focusAfter) {
    var drop = rank ? document.querySelector('#slots .slot-drop[data-rank="' + rank + '"]') : el("pool");
    var from = card.parentElement;
    if (rank) {
      var other = drop.querySelector(".card");
      if (other && other !== card) { from.appendChild(other); }
    }
    drop.appendChild(card);
    select(null);
    updateRanking();
    var r = cardRank(card);
    var n = document.querySelectorAll("#ranking .card").length;
    announce("Caricature " + card.dataset.letter + (r ? " ranked " + rankName(r, n) : " back among the unranked"));
    if (focusAfter) { focusAfter.focus(); }
  }

  function select(card) {
    if (selected) { selected.classList.remove("selected"); }
    selected = card;
    if (card) { card.classList.add("selected"); }
    document.querySelectorAll("#slots .slot-drop").forEach(function (d) { d.classList.toggle("target", !!card); });
  }

  function makeCard(item, n) {
    var letter = LETTERS[item.position - 1];
    var card = document.createElement("div");
    card.className = "card";
    card.tabIndex = 0;
    card.setAttribute("role", "group");
    card.dataset.position = item.position;
    card.dataset.letter = letter;
    var img = document.createElement("img");
    img.src = item.url;
    img.alt = "Caricature " + letter;
    var label = document.createElement("span");
    label.className = "letter";
    label.textContent = letter;
    label.setAttribute("aria-hidden", "true");
    var buttons = document.createElement("div");
    buttons.className = "rank-buttons";
    for (var r = 1; r <= n; r++) {
      var b = document.createElement("button");
      b.type = "button";
      b.dataset.rank = r;
      b.textContent = r;
      b.setAttribute("aria-label", "Rank caricature " + letter + " " + rankName(r, n));
      buttons.appendChild(b);
    }
    buttons.addEventListener("click", function (ev) {
      var b = ev.target.closest("button");
      if (!b) { return; }
      ev.stopPropagation();
      var r = Number(b.dataset.rank);
      assign(card, cardRank(card) === r ? null : r, b);
    });
    img.addEventListener("click", function () { select(selected === card ? null : card); });
    card.addEventListener("keydown", function (ev) {
      var k = ev.key;
      if (/^[1-9]$/.test(k) && Number(k) <= n) { ev.preventDefault(); assign(card, Number(k), card); }
      else if (k === "0" || k === "Backspace" || k === "Delete") { ev.preventDefault(); assign(card, null, card); }
    });
    card.appendChild(img);
    card.appendChild(label);
    card.appendChild(buttons);
    return card;
  }

  function buildRanking(trial) {
    sortables.forEach(function (s) { s.destroy(); });
    sortables = [];
    select(null);
    var n = trial.items.length;
    el("reference").hidden = !trial.reference;
    if (trial.reference) { el("reference-img").src = trial.reference.url; }
    else { el("reference-img").removeAttribute("src"); }
    var pool = el("pool");
    pool.innerHTML = "";
    trial.items.forEach(function (item) { pool.appendChild(makeCard(item, n)); });
    var slots = el("slots");
    slots.innerHTML = "";
    for (var r = 1; r <= n; r++) {
      var li = document.createElement("li");
      li.className = "slot";
      var head = document.createElement("span");
      head.className = "slot-head";
      head.innerHTML = "<b>" + r + "</b>" + (r === 1 ? " best" : r === n ? " worst" : "");
      var drop = document.createElement("div");
      drop.className = "slot-drop";
      drop.dataset.rank = r;
      drop.addEventListener("click", function (ev) {
        if (selected && !ev.target.closest("button")) { assign(selected, Number(this.dataset.rank), null); }
      });
      li.appendChild(head);
      li.appendChild(drop);
      slots.appendChild(li);
    }
    var options = { group: "ranking", animation: 0, ghostClass: "ghost",
                    filter: "button", preventOnFilter: false, onEnd: updateRanking };
    sortables.push(Sortable.create(pool, Object.assign({}, options, { sort: false })));
    Array.prototype.forEach.call(slots.querySelectorAll(".slot-drop"), function (drop) {
      sortables.push(Sortable.create(drop, Object.assign({}, options, {
        onAdd: function (evt) {
          // one card per rank: the card that was there goes where the new one came from
          Array.prototype.forEach.call(drop.querySelectorAll(".card"), function (c) {
            if (c !== evt.item) { evt.from.appendChild(c); }
          });
          updateRanking();
        }
      })));
    });
    updateRanking();
    var task = studyText("ranking_task", n);
    if (task !== null) { el("ranking-task").textContent = task; }
    else {
      el("ranking-task").innerHTML = "Rank the " + n + " caricatures of this face from <strong>best (1)</strong> to <strong>worst (" + n + ")</strong>.";
    }
  }

  async function showRanking(st) {
    var trial = st.trial;
    show("loading", true);
    await loadAll((trial.reference ? [trial.reference.url] : []).concat(
      trial.items.map(function (i) { return i.url; })));
    buildRanking(trial);
    show("instructions", trial.kind === "practice");
    await reveal("ranking", trial);
  }

  el("ranking-submit").addEventListener("click", function () {
    var cards = Array.prototype.slice.call(document.querySelectorAll("#ranking .card"));
    var ranks = cards.map(function (c) { return [Number(c.dataset.position), cardRank(c)]; })
      .sort(function (a, b) { return a[0] - b[0]; })
      .map(function (pr) { return pr[1]; });
    if (ranks.some(function (r) { return !r; })) { return; }
    el("ranking-submit").disabled = true;
    post("/answers", { trial_id: current.trial.id, submission_id: newId(), rt_ms: elapsed(), ranks: ranks });
  });

  /* ----------------------------------------------------------------- Likert */
  function buildLikert(trial) {
    var grid = el("likert-grid");
    grid.innerHTML = "";
    var count = trial.items.length;
    el("likert-task").textContent = studyText("likert_intro", count) ||
      ("Part 2: here " + (count === 1 ? "is one caricature" : "are " + count + " caricatures") +
       " made the same way. How much do you agree with each statement about " +
       (count === 1 ? "it" : "them") + "?");
    var labels = (trial.scale && trial.scale.labels) || LABELS;
    trial.items.forEach(function (item, i) {
      var img = document.createElement("img");
      img.src = item.url;
      img.alt = "Caricature " + (i + 1) + " of " + trial.items.length;
      grid.appendChild(img);
    });
    var box = el("likert-items");
    box.innerHTML = "";
    trial.statements.forEach(function (s, si) {
      var fs = document.createElement("fieldset");
      fs.className = "likert-item";
      var legend = document.createElement("legend");
      legend.textContent = s.text;
      fs.appendChild(legend);
      var scale = document.createElement("div");
      scale.className = "scale";
      scale.style.setProperty("--points", labels.length);
      labels.forEach(function (label, li) {
        var id = "s" + si + "v" + (li + 1);
        var wrap = document.createElement("label");
        wrap.htmlFor = id;
        var input = document.createElement("input");
        input.type = "radio";
        input.name = s.id;
        input.value = li + 1;
        input.id = id;
        var span = document.createElement("span");
        span.textContent = label;
        wrap.appendChild(input);
        wrap.appendChild(span);
        scale.appendChild(wrap);
      });
      fs.appendChild(scale);
      box.appendChild(fs);
    });
    updateLikert();
  }

  function likertScores() {
    var scores = {}, missing = 0;
    current.trial.statements.forEach(function (s) {
      var checked = document.querySelector('#likert-items input[name="' + s.id + '"]:checked');
      if (checked) { scores[s.id] = Number(checked.value); } else { missing++; }
    });
    return { scores: scores, missing: missing };
  }

  function updateLikert() {
    if (!current || current.trial.kind !== "likert") {
      el("likert-submit").disabled = true;
      return;
    }
    var m = likertScores().missing;
    el("likert-submit").disabled = m > 0;
    el("likert-hint").textContent = m ? m + " statement" + (m > 1 ? "s" : "") + " left to answer." : "";
  }

  el("likert-items").addEventListener("change", updateLikert);

  async function showLikert(st) {
    var trial = st.trial;
    show("loading", true);
    await loadAll(trial.items.map(function (i) { return i.url; }));
    current = { trial: trial, t0: performance.now() };
    buildLikert(trial);
    await reveal("likert", trial);
    updateLikert();
  }

  el("likert-form").addEventListener("submit", function (ev) {
    ev.preventDefault();
    var r = likertScores();
    if (r.missing) { return; }
    el("likert-submit").disabled = true;
    post("/answers", { trial_id: current.trial.id, submission_id: newId(), rt_ms: elapsed(), scores: r.scores });
  });

  /* --------------------------------------------------------------- pairwise */
  var pairwise = window.CaristudyPairwise ? window.CaristudyPairwise({
    el: el, show: show, loadAll: loadAll, reveal: reveal, post: post, newId: newId,
    elapsed: elapsed, studyText: studyText, current: function () { return current; }
  }) : null;

  /* --------------------------------------------------------------- withdraw */
  el("withdraw").addEventListener("click", async function () {
    if (!window.confirm("Withdraw from the study? Your answers will not be used.")) { return; }
    await send("POST", "/withdraw", {});
    clearPending();
    location.href = DONE;
  });

  window.addEventListener("offline", function () { show("offline", true); });

  /* An answer sent before a reload or a lost connection is delivered first. */
  async function start() {
    var pending = loadPending();
    if (pending) {
      await send("POST", pending.path, pending.body);
      clearPending();
    }
    await refresh();
  }

  start();
})();
