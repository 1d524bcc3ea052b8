// pathfarm dashboard: plain JavaScript, no libraries. The pages are rendered by the
// server; this keeps them fresh (fragments swapped in, the job's SSE stream applied to
// its grid) and sends the few actions a person takes (submit, cancel, retry) to the REST
// API, authenticated by the HttpOnly cookie the sign-in form set.
(function () {
  "use strict";

  var STAGES = ["render", "flow", "filter"];
  var GLYPHS = { pending: "·", queued: "○", running: "◐", done: "✓", failed: "✕" };
  var ACTIVE = ["queued", "running"];
  var RETRYABLE = ["failed", "cancelled"];

  function duration(seconds) {
    if (seconds === null || seconds === undefined || !isFinite(seconds)) return "—";
    if (seconds < 10) return seconds.toFixed(1) + " s";
    if (seconds < 60) return Math.round(seconds) + " s";
    var total = Math.round(seconds), minutes = Math.floor(total / 60), secs = total % 60;
    if (minutes < 60) return minutes + " min " + String(secs).padStart(2, "0") + " s";
    return Math.floor(minutes / 60) + " h " + String(minutes % 60).padStart(2, "0") + " min";
  }

  function localTime(epoch) {
    return new Date(epoch * 1000).toLocaleString();
  }

  // <time datetime=ISO> rendered in UTC by the server -> the reader's own clock, as a tooltip
  // where the text says "3 min ago", as the text otherwise.
  function localizeTimes(root) {
    root.querySelectorAll("time[datetime]").forEach(function (el) {
      var when = Date.parse(el.getAttribute("datetime"));
      if (isNaN(when)) return;
      var text = new Date(when).toLocaleString();
      if (/ago|just now/.test(el.textContent)) el.title = text; else el.textContent = text;
    });
  }

  // Tiny renders are scaled up by a whole factor (at most data-crisp-factor), so their
  // pixels stay crisp, and are never wider than data-crisp pixels or the room they have.
  function scaleCrisp(root) {
    root.querySelectorAll("[data-crisp]").forEach(function (el) {
      function fit() {
        var natural = el.naturalWidth || el.videoWidth;
        if (!natural) return;
        var box = el.closest("[data-crisp-box]") || el.parentElement;
        var room = Math.min(parseInt(el.dataset.crisp, 10), box.clientWidth);
        var factor = Math.min(parseInt(el.dataset.crispFactor || "4", 10), Math.floor(room / natural));
        el.style.width = (natural <= room ? natural * factor : room) + "px";
      }
      if (el.tagName === "VIDEO") el.addEventListener("loadedmetadata", fit);
      else if (el.complete) fit();
      else el.addEventListener("load", fit);
    });
  }

  function timeElement(epoch) {
    if (!epoch) return "—";
    return '<time datetime="' + new Date(epoch * 1000).toISOString() + '">' + localTime(epoch) + "</time>";
  }

  function signedOut(response) {
    if (response.status === 401) { window.location.href = "/"; return true; }
    return false;
  }

  function errorText(response) {
    return response.text().then(function (text) {
      try { return JSON.parse(text).detail || text; } catch (e) { return text || response.statusText; }
    });
  }

  // Fragments: <div data-fragment=URL data-every=MS> is replaced by a fresh render of URL.
  function refreshFragment(el) {
    if (el.dataset.busy) return Promise.resolve();
    el.dataset.busy = "1";
    return fetch(el.dataset.fragment, { credentials: "same-origin", cache: "no-store" })
      .then(function (response) {
        if (signedOut(response) || !response.ok) return null;
        return response.text();
      })
      .then(function (html) {
        if (html !== null) { el.innerHTML = html; localizeTimes(el); }
      })
      .catch(function () { /* the next round tries again */ })
      .finally(function () { delete el.dataset.busy; });
  }

  function startFragments() {
    document.querySelectorAll("[data-fragment]").forEach(function (el) {
      var every = parseInt(el.dataset.every || "5000", 10);
      if (el.dataset.load === "now") refreshFragment(el);
      setInterval(function () { if (!document.hidden) refreshFragment(el); }, every);
    });
  }

  // The new-job form: JSON for a built-in scene, multipart with the bundle otherwise.
  function startNewJobForm(form) {
    var scene = form.querySelector("#scene");
    var uploads = form.querySelectorAll(".upload-only");
    var problem = form.querySelector(".form-error");
    function showUploads() {
      uploads.forEach(function (el) { el.hidden = scene.value !== "upload"; });
    }
    scene.addEventListener("change", showUploads);
    showUploads();

    form.addEventListener("submit", function (event) {
      event.preventDefault();
      problem.hidden = true;
      var data = new FormData(form);
      var filter = String(data.get("filter")).split(":");
      var spec = {
        spp: parseInt(data.get("spp"), 10),
        filter: { method: filter[0], temporal: filter[1] === "temporal" },
        priority: parseInt(data.get("priority") || "0", 10),
      };
      var frames = String(data.get("frames") || "").trim();
      if (frames) spec.frames = frames;
      var width = parseInt(data.get("width"), 10), height = parseInt(data.get("height"), 10);
      if (width || height) spec.resolution = [width, height];
      var animation = form.querySelector("#animation").files[0];
      if (!animation) { send(spec); return; }
      // Submit stays disabled while the file is read: a second press sent a second job.
      var button = form.querySelector("button[type=submit]");
      button.disabled = true;
      animation.text().then(function (text) {
        button.disabled = false;
        try { spec.animation = JSON.parse(text); } catch (error) {
          problem.textContent = "The animation file " + animation.name + " is not JSON: " + error.message;
          problem.hidden = false;
          return;
        }
        send(spec);
      }, function (error) {
        button.disabled = false;
        problem.textContent = "The animation file " + animation.name + " could not be read: " + error.message;
        problem.hidden = false;
      });
    });

    function send(spec) {
      var request;
      if (scene.value === "upload") {
        var file = form.querySelector("#bundle").files[0];
        if (!file) { problem.textContent = "Choose a .zip or .xml bundle to upload."; problem.hidden = false; return; }
        var body = new FormData();
        body.append("bundle", file);
        body.append("spec", JSON.stringify(spec));
        request = { method: "POST", body: body, credentials: "same-origin" };
      } else {
        spec.scene = scene.value;
        request = { method: "POST", body: JSON.stringify(spec), credentials: "same-origin",
                    headers: { "Content-Type": "application/json" } };
      }
      var button = form.querySelector("button[type=submit]");
      button.disabled = true;
      fetch("/api/v1/jobs", request)
        .then(function (response) {
          if (signedOut(response)) return;
          if (response.status === 201) {
            return response.json().then(function (created) { window.location.href = "/jobs/" + created.id; });
          }
          return errorText(response).then(function (text) { problem.textContent = text; problem.hidden = false; });
        })
        .catch(function (error) { problem.textContent = "The farm did not answer: " + error; problem.hidden = false; })
        .finally(function () { button.disabled = false; });
    }
  }

  // One job's page: the status embedded by the server, then every `status` event of the
  // SSE stream, applied in place; the panels below (previews, report, errors) are fetched
  // again whenever what they show may have changed.
  function startJobPage(page) {
    var status = JSON.parse(document.getElementById("job-status").textContent);
    var panels = document.getElementById("panels");
    var detail = document.getElementById("stage-detail");
    var actionError = page.querySelector(".action-error");
    var source = null;
    var selected = null;
    var panelsKey = keyOfPanels(status);
    var panelsBusy = false, panelsStale = false;
    var workers = document.getElementById("workers");
    var workersAskedAt = 0;

    function terminal(state) { return ACTIVE.indexOf(state) < 0; }

    function keyOfPanels(s) {
      var parts = [s.state, s.errors.length, s.finalize.state];
      // a render writes the frame's noisy preview, a filter its filtered one
      s.frames.forEach(function (frame) {
        parts.push(frame.render.state + (frame.render.finished || ""), frame.filter.state + (frame.filter.finished || ""));
      });
      return parts.join("|");
    }

    function recordOf(s, task) {
      if (task === "finalize") return s.finalize;
      var parts = task.split(":"), t = parseInt(parts[1], 10);
      for (var i = 0; i < s.frames.length; i++) if (s.frames[i].t === t) return s.frames[i][parts[0]];
      return null;
    }

    function cellState(record) {
      if (!record) return "none";
      return record.state === "pending" && record.queued ? "queued" : record.state;
    }

    function paintCell(button, task, record) {
      var state = cellState(record);
      var label = (task === "finalize" ? "finalize" : task.replace(":", " of frame ")) + ": " + state;
      button.className = button.className.replace(/\bstate-\S+/, "state-" + state);
      button.title = label;
      button.setAttribute("aria-label", label);
      var glyph = GLYPHS[state] || "";
      button.textContent = task === "finalize" ? glyph + " contact sheet, video, report" : glyph;
    }

    function field(name) { return page.querySelector('[data-field="' + name + '"]'); }

    // The ETA counts down between the events that bring a new one: a stage that runs
    // long sends none. eta_at is the server's clock; this is how far ours is ahead of
    // it (the page's own render time, so the network's delay is in it too).
    var etaFrom = Date.now();
    var clockAhead = Date.now() - parseFloat(page.dataset.serverNow) * 1000;
    if (!isFinite(clockAhead)) clockAhead = 0;
    function showEta() {
      var eta = status.eta_s;
      field("eta").textContent = terminal(status.state) || eta === null || eta === undefined ? "—"
        : duration(Math.max(0, eta - (Date.now() - etaFrom) / 1000));
    }

    function render(s) {
      s.frames.forEach(function (frame) {
        STAGES.forEach(function (stage) {
          var task = stage + ":" + frame.t;
          var button = page.querySelector('[data-task="' + task + '"]');
          if (button) paintCell(button, task, frame[stage]);
        });
      });
      paintCell(page.querySelector('[data-task="finalize"]'), "finalize", s.finalize);
      var badge = field("state");
      badge.textContent = s.state;
      badge.className = "badge state-" + s.state;
      var bar = field("bar");
      bar.style.width = (s.progress * 100).toFixed(1) + "%";
      bar.className = "progress-bar state-" + s.state;
      bar.parentElement.setAttribute("aria-valuenow", s.done);
      field("progress").textContent = s.done + " / " + s.total + " stages";
      // From when the server computed it (a cached status is older than its arrival),
      // on our clock, and never from the future.
      etaFrom = s.eta_at ? Math.min(s.eta_at * 1000 + clockAhead, Date.now()) : Date.now();
      showEta();
      field("started").innerHTML = timeElement(s.started);
      field("finished").innerHTML = timeElement(s.finished);
      page.querySelector('[data-action="cancel"]').disabled = acting || ACTIVE.indexOf(s.state) < 0;
      page.querySelector('[data-action="retry"]').disabled = acting || RETRYABLE.indexOf(s.state) < 0;
      if (selected) showDetail(selected, false);
    }

    function refreshPanels() {
      if (panelsBusy) { panelsStale = true; return; }
      panelsBusy = true;
      var failed = false;
      fetch(page.dataset.panels, { credentials: "same-origin", cache: "no-store" })
        .then(function (response) {
          if (signedOut(response)) return null;
          // a 503 while Redis is away: this change's panels would otherwise never come,
          // since the next event may bring the same key
          if (!response.ok) { failed = true; return null; }
          return response.text();
        })
        .then(function (html) {
          if (html !== null) { panels.innerHTML = html; localizeTimes(panels); scaleCrisp(panels); }
        })
        .catch(function () { failed = true; })
        .finally(function () {
          panelsBusy = false;
          if (panelsStale) { panelsStale = false; setTimeout(refreshPanels, 500); }
          else if (failed) setTimeout(refreshPanels, 3000);
        });
    }

    function apply(next) {
      status = next;
      render(next);
      var key = keyOfPanels(next);
      if (key !== panelsKey) { panelsKey = key; refreshPanels(); }
      // what the workers do changes with the job: ask again, but not more than every 2 s
      if (workers && Date.now() - workersAskedAt > 2000) { workersAskedAt = Date.now(); refreshFragment(workers); }
    }

    function follow() {
      if (source || terminal(status.state)) return;
      source = new EventSource(page.dataset.events);
      source.addEventListener("status", function (event) { apply(JSON.parse(event.data)); });
      source.addEventListener("end", function (event) {
        source.close();
        source = null;
        var last = JSON.parse(event.data);
        if (last.state === "deleted") { window.location.href = "/"; return; }
        apply(last);
        // the server reuses the workers' answers for 2 s: ask once more after that
        if (workers) setTimeout(function () { refreshFragment(workers); }, 2500);
      });
      // On a dropped connection EventSource reconnects by itself; an answer other than
      // 200 to a reconnect (401 once signed out, 404 once deleted, 503) closes it for
      // good, and the page would sit on its last state. Ask the job itself then (which
      // signs a signed-out page out), and follow it again a little later.
      var stream = source;
      stream.addEventListener("error", function () {
        if (stream.readyState !== EventSource.CLOSED || source !== stream) return;
        source = null;
        fetch(status.links.self, { credentials: "same-origin", cache: "no-store" })
          .then(function (response) {
            if (signedOut(response)) return null;
            if (response.status === 404) { window.location.href = "/"; return null; }
            return response.ok ? response.json() : null;
          })
          .then(function (next) { if (next) apply(next); })
          .catch(function () {})
          .finally(function () { setTimeout(follow, 5000); });
      });
    }

    function showDetail(task, scroll) {
      var record = recordOf(status, task);
      if (!record) return;
      page.querySelectorAll(".cell.selected").forEach(function (el) { el.classList.remove("selected"); });
      var cell = page.querySelector('[data-task="' + task + '"]');
      if (cell) cell.classList.add("selected");
      var changed = selected !== task;
      selected = task;
      var part = function (name) { return detail.querySelector('[data-detail="' + name + '"]'); };
      part("title").textContent = task === "finalize" ? "finalize" : task.replace(":", " of frame ");
      part("state").textContent = cellState(record);
      part("attempts").textContent = String(record.attempts);
      part("worker").textContent = record.worker ? record.worker + (record.pid ? " (pid " + record.pid + ")" : "") : "—";
      part("seconds").textContent = duration(record.seconds);
      var error = part("error");
      error.hidden = !record.error;
      error.textContent = record.error || "";
      if (changed) { part("log").hidden = true; part("log").textContent = ""; }
      detail.hidden = false;
      if (scroll) detail.scrollIntoView({ block: "nearest" });
    }

    function logName(task) {
      if (task === "finalize") return "finalize";
      var parts = task.split(":");
      return parts[0] + "-" + String(parts[1]).padStart(4, "0");
    }

    function showLog() {
      var out = detail.querySelector('[data-detail="log"]');
      out.hidden = false;
      out.textContent = "loading…";
      fetch(page.dataset.logs.replace("{name}", logName(selected)), { credentials: "same-origin", cache: "no-store" })
        .then(function (response) {
          if (signedOut(response)) return "";
          if (response.status === 404) return "No log yet: this stage has not run.";
          return response.ok ? response.text() : errorText(response);
        })
        .then(function (text) { out.textContent = text || "(empty log)"; out.scrollTop = out.scrollHeight; })
        .catch(function (error) { out.textContent = "Could not fetch the log: " + error; });
    }

    // Cancel and retry are disabled while one is in flight: a double click sent a
    // second POST, whose 409 ("cannot retry a queued job") showed as an error although
    // the first had worked.
    var acting = false;
    function act(name) {
      if (acting) return;
      acting = true;
      render(status);
      actionError.hidden = true;
      fetch(page.dataset[name], { method: "POST", credentials: "same-origin" })
        .then(function (response) {
          if (signedOut(response)) return;
          if (!response.ok) {
            return errorText(response).then(function (text) { actionError.textContent = text; actionError.hidden = false; });
          }
          return response.json().then(function (next) { apply(next); follow(); });
        })
        .catch(function (error) { actionError.textContent = "The farm did not answer: " + error; actionError.hidden = false; })
        .finally(function () { acting = false; render(status); });
    }

    page.addEventListener("click", function (event) {
      var target = event.target.closest("[data-task], [data-action]");
      if (!target) return;
      if (target.dataset.task) { showDetail(target.dataset.task, true); return; }
      var action = target.dataset.action;
      if (action === "cancel" || action === "retry") act(action);
      else if (action === "log") showLog();
      else if (action === "close-detail") {
        detail.hidden = true;
        selected = null;
        page.querySelectorAll(".cell.selected").forEach(function (el) { el.classList.remove("selected"); });
      }
    });

    render(status);
    follow();
    setInterval(showEta, 1000);
    // A failed or cancelled job may be retried from elsewhere (the API, another tab):
    // look every 10 s, and follow it again once it runs.
    setInterval(function () {
      if (source || RETRYABLE.indexOf(status.state) < 0 || document.hidden) return;
      fetch(status.links.self, { credentials: "same-origin", cache: "no-store" })
        .then(function (response) { return signedOut(response) || !response.ok ? null : response.json(); })
        .then(function (next) { if (next && next.state !== status.state) { apply(next); follow(); } })
        .catch(function () {});
    }, 10000);
  }

  document.addEventListener("DOMContentLoaded", function () {
    localizeTimes(document);
    scaleCrisp(document);
    startFragments();
    var form = document.getElementById("new-job");
    if (form) startNewJobForm(form);
    var page = document.getElementById("job-page");
    if (page) startJobPage(page);
  });
})();
