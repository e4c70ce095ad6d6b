/* The pairwise trial (study_app/pairwise.py): two caricatures side by side; the
 * participant chooses the better one with a tap or click, or with the arrow keys
 * (left / right, down for "no difference" where the study offers it).  The answer
 * goes through study.js's post(): kept in localStorage until acknowledged, with
 * a client submission id, like every other answer.
 *
 * study.js calls window.CaristudyPairwise(api) once with its helpers and gets
 * back {show(st)}.
 */
(function () {
  "use strict";

  window.CaristudyPairwise = function (api) {
    var el = api.el;
    var busy = true;   // no answer before the images are shown, nor two for one trial

    function choose(value) {
      var trial = api.current() && api.current().trial;
      if (busy || !trial || trial.kind !== "pairwise") { return; }
      if (value === 0 && !trial.no_difference) { return; }
      busy = true;
      api.post("/answers", { trial_id: trial.id, submission_id: api.newId(),
                             rt_ms: api.elapsed(), chosen: value });
    }

    ["pairwise-left", "pairwise-right", "pairwise-same"].forEach(function (id) {
      el(id).addEventListener("click", function () { choose(Number(this.dataset.chosen)); });
    });
    document.addEventListener("keydown", function (ev) {
      if (el("pairwise").hidden || ev.altKey || ev.ctrlKey || ev.metaKey) { return; }
      var value = { ArrowLeft: 1, ArrowRight: 2, ArrowDown: 0 }[ev.key];
      if (value === undefined) { return; }
      ev.preventDefault();
      choose(value);
    });

    async function show(st) {
      var trial = st.trial;
      busy = true;
      api.show("loading", true);
      await api.loadAll((trial.reference ? [trial.reference.url] : []).concat(
        trial.items.map(function (i) { return i.url; })));
      el("pairwise-reference").hidden = !trial.reference;
      if (trial.reference) { el("pairwise-reference-img").src = trial.reference.url; }
      el("pairwise-left-img").src = trial.items[0].url;
      el("pairwise-right-img").src = trial.items[1].url;
      el("pairwise-same").hidden = !trial.no_difference;
      var task = api.studyText("pairwise_task", 2);
      if (task !== null) { el("pairwise-task").textContent = task; }
      await api.reveal("pairwise", trial);
      busy = false;
    }

    return { show: show };
  };
})();
