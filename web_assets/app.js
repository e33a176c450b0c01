/* bevpf console: the operator page. Plain browser JavaScript, no dependencies, no build step.
 *
 * State comes from the /api/stream websocket (the JSON of GET /api/state, pushed on every change), with
 * polling of /api/state while the websocket is down. Every control calls the REST API (OpenAPI at
 * /docs); the server answers with the new state. Poses on the wire are UTM metres and radians; the page
 * shows headings in degrees (counter-clockwise from east).
 *
 * Bandwidth (the robot's Wi-Fi; see docs/console.md): the state stream is flow-controlled (the page
 * acknowledges each state, `?ack=1`, and gets at most STATE_MAX_HZ a second); each panel <img> reloads
 * at its own rate (chosen in its caption, kept in localStorage; `off` stops it) and never more often
 * than twice its last download time, only when the state changed; the time plots append the readouts
 * of each state and fetch /api/history only after a jump. A lag probe (GET /api/health every
 * PROBE_PERIOD_MS) and the map view's own (posted by its iframe) drive the "link degraded" badge.
 *
 * Reconnects: a closed stream, a failed or timed-out probe, or the browser going offline marks the link
 * down at once (a banner over the map; the health badge goes stale); the stream is retried with
 * exponential backoff (RETRY_MS, capped, with jitter), at once when the browser is back online or a probe
 * answers. On return the stream's first message is the current state — one snapshot, nothing replayed —
 * and the page refetches what a state does not carry (the plots' history, the parameters' changed keys,
 * the log list); the map view is reloaded if it does not report back by itself. Control actions made
 * while the link is down are refused with a message, never queued; one whose request was lost on the
 * way is not resent (the message says to check the state).
 *
 * What-if (the What-if card): a second parameter set over the current run's frames (POST /api/whatif);
 * its per-frame curves (GET /api/whatif) are fetched once per what-if — when the state's `whatif`
 * summary changes — and overlaid on the ESS and error plots in the what-if's teal.
 *
 * Layouts (style.css): the desktop's three columns; below 1100 px wide the map first, the controls, all
 * panels and the plots in drawers (the dock's buttons), the camera and the estimate beside the map.
 */
'use strict';

(() => {
  const $ = (id) => document.getElementById(id);
  const DEG = 180 / Math.PI;
  const STATE_MAX_HZ = 10;          // most state messages a second the page asks for
  const PANEL_RATES_HZ = { rgb: 1, depth: 0.5, bev_c: 1, bev_g: 0.5, aerial_f: 0.5, likelihood: 1 }; // defaults
  const PANEL_CHOICES = [['0', 'off'], ['0.2', '0.2/s'], ['0.5', '0.5/s'], ['1', '1/s'], ['2', '2/s'], ['5', '5/s'],
    ['Infinity', 'every state']];
  const PROBE_PERIOD_MS = 2000;     // API lag probe
  const DEGRADED_RTT_MS = 500;      // median round trip above which the link is degraded …
  const RECOVERED_RTT_MS = 250;     // … and below which it is not any more
  const HISTORY_GAP_REFETCH_MS = 5000; // frames skipped by the stream: fill the plots in from /api/history
  const PROBE_TIMEOUT_MS = 3000;    // a probe unanswered this long: the link is down
  const RETRY_MS = [250, 500, 1000, 1600]; // stream reconnect backoff (the last repeats), each +0–20 % jitter
  const OPEN_TIMEOUT_MS = 4000;     // a stream that does not open in this long is retried
  const POLL_AFTER_FAILURES = 3;    // the stream failing this often while HTTP answers: poll /api/state
  const MAP_REPORT_WAIT_MS = 4000;  // after a reconnect, a map view silent this long is reloaded
  const HEALTH_STATES = ['idle', 'tracking', 'uncertain', 'lost'];

  const ui = {
    state: null,          // the last state JSON
    params: null,         // live parameters (GET/PUT /api/params)
    changed: new Set(),   // keys that differ from the config files
    t0: 0,                // stamp of the log's first frame (history t − t0 = seconds since start)
    history: null,        // plot series: {frame, t, ess, alpha, sigma2, error_m} (arrays), for `historyKey`
    historyKey: null,     // log path + init frame the series belong to
    historyBusy: false,
    historyTimer: null,
    historyDue: Infinity, // when the scheduled /api/history fetch runs (ms, performance.now)
    whatif: null,         // the what-if run per frame (GET /api/whatif), for `whatifKey`
    whatifKey: null,      // log path + the state's `whatif` summary it belongs to (null: none)
    whatifBusy: false,    // this page's POST /api/whatif is on its way
  };

  // ------------------------------------------------------------------------------------ REST

  async function api(method, path, body) {
    const control = !['GET', 'HEAD'].includes(method);
    if (control && stream.down) {
      const text = `Not sent: the link to the console is down (${path}). Try again once it is back.`;
      toast(text);
      throw shown(new Error(text));
    }
    const options = { method, headers: {} };
    if (body !== undefined) {
      options.headers['Content-Type'] = 'application/json';
      options.body = JSON.stringify(body);
    }
    let response;
    try {
      response = await fetch(path, options);
    } catch (err) {
      toast(control
        ? `${path}: no answer, the link dropped — the action may not have reached the console and is not resent: check the state once the link is back`
        : `${path}: the console does not answer (${err.message})`);
      if (control) linkLost('a request got no answer');
      throw shown(err);
    }
    const text = await response.text();
    const data = text ? JSON.parse(text) : null;
    if (!response.ok) {
      const detail = data && data.detail ? (typeof data.detail === 'string' ? data.detail : JSON.stringify(data.detail)) : response.statusText;
      toast(detail);
      throw shown(new Error(detail));
    }
    return data;
  }

  // An error the operator has been shown (a toast): a control's handler need not catch it.
  function shown(error) {
    error.shownToOperator = true;
    return error;
  }
  window.addEventListener('unhandledrejection', (event) => {
    if (event.reason && event.reason.shownToOperator) event.preventDefault();
  });

  async function command(path, body, method = 'POST') {
    const state = await api(method, path, body);
    if (state && state.version !== undefined) onState(state);
    return state;
  }

  let toastTimer = null;
  function toast(text, kind = 'error') {
    const el = $('toast');
    el.textContent = text;
    el.className = `toast ${kind === 'info' ? 'info' : ''}`;
    el.hidden = false;
    clearTimeout(toastTimer);
    toastTimer = setTimeout(() => { el.hidden = true; }, 7000);
  }

  // ------------------------------------------------------------------------------------ state stream

  // The stream's connection: `down` from the moment the link is known lost until the stream is back.
  const stream = {
    socket: null,
    down: false,
    downSince: null,      // performance.now() when the link was lost
    failures: 0,          // stream attempts failed in a row
    retryTimer: null,
    resync: null,         // {since: ms, downMs} while the first state after a reconnect is awaited
    httpOkAt: -Infinity,  // when the last probe that answered was sent
  };
  let pollTimer = null;

  function streamUrl() {
    return `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/api/stream?ack=1&max_rate_hz=${STATE_MAX_HZ}`;
  }

  function connect() {
    clearTimeout(stream.retryTimer);
    stream.retryTimer = null;
    if (stream.socket) return;
    const ws = new WebSocket(streamUrl());
    stream.socket = ws;
    const openTimer = setTimeout(() => { if (ws.readyState === WebSocket.CONNECTING) ws.close(); }, OPEN_TIMEOUT_MS);
    ws.onopen = () => {
      clearTimeout(openTimer);
      stream.failures = 0;
      setConn('live', 'state stream: live');
      stopPolling();
      if (stream.down) stream.resync = { since: performance.now(), downMs: performance.now() - stream.downSince };
    };
    ws.onmessage = (message) => {
      const s = JSON.parse(message.data);
      link.count('state', message.data.length);
      onState(s);
      if (stream.resync) resynchronised();
      // Flow control: the next state comes once this one is taken (the newest by then).
      if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ ack: s.version }));
    };
    ws.onclose = () => {
      clearTimeout(openTimer);
      if (stream.socket !== ws) return;
      stream.socket = null;
      stream.failures += 1;
      linkLost('the state stream closed');
      // The stream keeps failing while HTTP answers (websockets blocked on the way): poll meanwhile.
      if (stream.failures >= POLL_AFTER_FAILURES && stream.httpOkAt > stream.downSince) startPolling();
      scheduleReconnect();
    };
  }

  function scheduleReconnect(delayMs) {
    if (stream.socket) return;
    const base = RETRY_MS[Math.min(Math.max(stream.failures - 1, 0), RETRY_MS.length - 1)];
    const wait = delayMs ?? base * (1 + 0.2 * Math.random());
    clearTimeout(stream.retryTimer);
    stream.retryTimer = setTimeout(connect, wait);
    if (stream.down) showBanner(`Link to the console lost — retrying${wait >= 900 ? ` in ${(wait / 1000).toFixed(0)} s` : ''}…`);
  }

  // The link is lost (the stream closed, a probe failed, the browser went offline): say so at once,
  // close a stream that may be half dead, and retry.
  function linkLost(reason) {
    if (!stream.down) {
      stream.down = true;
      stream.downSince = performance.now();
      stream.resync = null;
      document.body.classList.add('link-down');
      $('health').classList.add('stale');
      setConn('down', `state stream: down (${reason}); reconnecting`);
      showBanner('Link to the console lost — reconnecting…');
    }
    if (stream.socket && stream.socket.readyState !== WebSocket.CLOSED) {
      const ws = stream.socket;
      stream.socket = null;
      ws.onclose = null;
      ws.close();
      scheduleReconnect();
    }
  }

  // The first state after a reconnect is in: the page shows the present. Refetch what a state does not
  // carry, and check that the map view came back too.
  function resynchronised() {
    const { since, downMs } = stream.resync;
    stream.resync = null;
    stream.down = false;
    document.body.classList.remove('link-down');
    $('health').classList.remove('stale');
    scheduleHistory(0);
    ui.whatifKey = undefined; // refetch the what-if's curves too
    if (ui.state) syncWhatIf(ui.state);
    loadLogs();
    tickPanels();
    const took = performance.now() - since;
    showBanner(`Back online after ${(downMs / 1000).toFixed(1)} s — in sync`, 'back', 2500);
    document.body.dataset.resyncMs = String(Math.round(took));
    const reportsBefore = link.mapReports;
    setTimeout(() => {
      if (link.mapReports === reportsBefore && !stream.down) $('map').src = $('map').src; // viser did not retry
    }, MAP_REPORT_WAIT_MS);
  }

  let bannerTimer = null;
  function showBanner(text, kind = '', hideAfterMs = 0) {
    const el = $('link-banner');
    el.textContent = text;
    el.className = `link-banner ${kind}`;
    el.hidden = false;
    clearTimeout(bannerTimer);
    if (hideAfterMs) bannerTimer = setTimeout(() => { el.hidden = true; }, hideAfterMs);
  }

  function setConn(kind, title) {
    $('conn').className = `conn ${kind}`;
    $('conn').title = title;
  }

  function startPolling() {
    if (pollTimer) return;
    setConn('polling', 'state stream: reconnecting (polling meanwhile)');
    pollTimer = setInterval(async () => {
      try {
        const response = await fetch('/api/state');
        if (response.ok) onState(await response.json());
      } catch (_) { /* the server is away: keep trying */ }
    }, 700);
  }

  function stopPolling() {
    clearInterval(pollTimer);
    pollTimer = null;
  }

  function onState(s) {
    const previous = ui.state;
    if (previous && s.version < previous.version && s.log_path === previous.log_path) return; // stale
    ui.state = s;
    if (s.timestamp_s !== null && s.time_from_start_s !== null) ui.t0 = s.timestamp_s - s.time_from_start_s;
    if (!ui.params || JSON.stringify(s.params) !== JSON.stringify(ui.params)) {
      ui.params = s.params;
      renderParams();
      refreshChanged();
    }
    document.body.dataset.stateVersion = String(s.version);
    renderReadouts(s);
    renderHealth(s);
    renderEstimate(s);
    renderTransport(s);
    renderMarks(s);
    renderEvents(s);
    renderWhatIf(s);
    syncWhatIf(s);
    if (!previous || previous.version !== s.version) {
      refreshPanels(s.version);
      plotState(s);
    }
    if (s.status === 'error' && s.message && (!previous || previous.version !== s.version)) toast(s.message);
  }

  // ------------------------------------------------------------------------------------ readouts

  const fmt = (value, digits = 2, unit = '') => (value === null || value === undefined || Number.isNaN(value))
    ? '–' : `${Number(value).toFixed(digits)}${unit}`;

  function utmZone(epsg) {
    const zone = epsg % 100;
    return `${zone}${Math.floor(epsg / 100) === 326 ? 'N' : 'S'}`;
  }

  function renderReadouts(s) {
    $('ro-log').textContent = s.log_name;
    $('ro-log').title = s.log_path;
    const shown = s.frame_index !== null ? s.frame_index : s.cursor_frame;
    $('ro-frame').textContent = `${shown} / ${s.num_frames - 1}${s.frame_index === null ? ' (not init.)' : ''}`;
    $('ro-time').textContent = fmt(s.time_from_start_s, 1, ' s');
    $('ro-ess').textContent = s.ess === null ? '–' : `${s.ess.toFixed(0)} / ${s.num_particles}`;
    $('ro-alpha').textContent = fmt(s.alpha, 3);
    $('ro-sigma2').textContent = fmt(s.sigma2, 3);
    const error = $('ro-error');
    error.textContent = fmt(s.error_m, 2, ' m');
    error.style.color = s.error_m === null ? '' : s.error_m < 2 ? 'var(--ok)' : s.error_m < 10 ? 'var(--warn)' : 'var(--error)';
    $('ro-rate').textContent = s.playing && s.achieved_rate_hz ? `${s.achieved_rate_hz.toFixed(1)} Hz`
      : s.log_rate_hz ? `log ${s.log_rate_hz.toFixed(1)} Hz` : '–';
    const pill = $('status-pill');
    pill.dataset.status = s.status;
    pill.textContent = s.status.replace('_', ' ');
    pill.title = s.message || '';
  }

  // One localisation-health state (tracking, uncertain, lost; idle before initialisation) with its
  // reason; "—" while the console does not send one.
  function renderHealth(s) {
    const h = s.health;
    const known = h && HEALTH_STATES.includes(h.state);
    const el = $('health');
    el.dataset.state = known ? h.state : 'unknown';
    $('health-state').textContent = known ? h.state : '—';
    $('health-reason').textContent = known && h.reason ? h.reason : '';
    el.title = known ? `localisation ${h.state}${h.reason ? `: ${h.reason}` : ''}` : 'localisation health: not reported';
  }

  function renderEstimate(s) {
    const e = s.estimate;
    $('map-zone').textContent = `UTM ${utmZone(s.map.epsg)} (EPSG:${s.map.epsg})`;
    $('glance-error').textContent = fmt(s.error_m, 2, ' m');
    $('glance-error').style.color = $('ro-error').style.color;
    if (!e) {
      for (const id of ['est-e', 'est-n', 'est-h', 'est-ll', 'est-sd', 'glance-e', 'glance-n', 'glance-h', 'glance-sd']) $(id).textContent = '–';
      return;
    }
    $('glance-e').textContent = `${e.x.toFixed(1)} m`;
    $('glance-n').textContent = `${e.y.toFixed(1)} m`;
    $('glance-h').textContent = `${(e.theta * DEG).toFixed(1)}°`;
    $('glance-sd').textContent = `${fmt(Math.sqrt(Math.max(e.cov[0][0] + e.cov[1][1], 0) / 2), 2)} m`;
    $('est-e').textContent = `${e.x.toFixed(2)} m`;
    $('est-n').textContent = `${e.y.toFixed(2)} m`;
    $('est-h').textContent = `${(e.theta * DEG).toFixed(1)}°`;
    $('est-ll').textContent = `${e.lat.toFixed(6)}, ${e.lon.toFixed(6)}`;
    const sd = (i) => (e.cov[i][i] === null ? NaN : Math.sqrt(Math.max(e.cov[i][i], 0)));
    $('est-sd').textContent = `${fmt(sd(0), 2)} m, ${fmt(sd(1), 2)} m, ${fmt(sd(2) * DEG, 1)}°`;
  }

  function renderEvents(s) {
    const list = $('events');
    const key = s.events.join('\n');
    if (list.dataset.key === key) return;
    list.dataset.key = key;
    list.replaceChildren(...s.events.slice().reverse().map((text) => {
      const li = document.createElement('li');
      li.textContent = text;
      if (/failed|error|stopped|outside|refused/i.test(text)) li.className = 'error';
      return li;
    }));
  }

  // ------------------------------------------------------------------------------------ transport

  function renderTransport(s) {
    const initialised = s.frame_index !== null;
    const shown = initialised ? s.frame_index : s.cursor_frame;
    const slider = $('seek-slider');
    slider.max = String(Math.max(s.num_frames - 1, 0));
    // Not while the operator drags it, nor while its seek is on the way (a state sent before the seek
    // would pull it back for a moment).
    const held = slider.dataset.pending || (document.activeElement === slider && slider.dataset.dragging);
    if (!held) slider.value = String(shown);
    setUnlessFocused($('seek-frame'), shown);
    setUnlessFocused($('seek-time'), s.time_from_start_s === null ? '' : s.time_from_start_s.toFixed(2));
    $('seek-frame').max = String(s.num_frames - 1);
    $('btn-step').disabled = !initialised || s.status === 'at_end';
    $('btn-step-back').disabled = !initialised || s.earliest_frame === null || s.frame_index <= s.earliest_frame;
    $('btn-play').disabled = !initialised;
    $('icon-play').style.display = s.playing ? 'none' : '';
    $('icon-pause').style.display = s.playing ? '' : 'none';
    $('btn-play').setAttribute('aria-label', s.playing ? 'pause' : 'play');
    $('btn-rerun').disabled = !initialised;
    $('btn-global').disabled = !s.global_localise_available;
    $('btn-global').title = s.global_localise_available ? 'Initialise without a pose' : 'Global localisation is not available in this session';
    const speed = $('speed');
    if (document.activeElement !== speed) {
      const option = [...speed.options].find((o) => Math.abs(Number(o.value) - s.speed) < 1e-9);
      if (!option) speed.add(new Option(`${s.speed}×`, String(s.speed)));
      speed.value = option ? option.value : String(s.speed);
    }
    const progress = $('progress');
    progress.hidden = !s.progress;
    // A seek counts frames, a resume journal operations, a global search map tiles: the message says which.
    if (s.progress) progress.textContent = `${s.message || 'seeking'}: ${s.progress.done} / ${s.progress.total}`;
  }

  function setUnlessFocused(input, value) {
    if (document.activeElement !== input) input.value = value;
  }

  function bindTransport() {
    $('btn-play').onclick = () => command(ui.state && ui.state.playing ? '/api/pause' : '/api/play');
    $('btn-step').onclick = () => command('/api/step');
    $('btn-step-back').onclick = () => command('/api/step_back');
    const slider = $('seek-slider');
    slider.addEventListener('input', () => {
      slider.dataset.dragging = '1';
      $('seek-frame').value = slider.value;
    });
    slider.addEventListener('change', async () => {
      delete slider.dataset.dragging;
      slider.dataset.pending = slider.value;
      try {
        await command('/api/seek', { frame: Number(slider.value) });
      } finally {
        delete slider.dataset.pending;
        if (ui.state) renderTransport(ui.state);
      }
    });
    $('seek-frame').addEventListener('change', (event) => {
      const frame = Math.round(Number(event.target.value));
      if (Number.isFinite(frame)) command('/api/seek', { frame });
    });
    $('seek-time').addEventListener('change', (event) => {
      const time = Number(event.target.value);
      if (Number.isFinite(time)) command('/api/seek', { time_s: time });
    });
    $('speed').addEventListener('change', (event) => command('/api/speed', { factor: Number(event.target.value) }));
    document.addEventListener('keydown', (event) => {
      const tag = (event.target && event.target.tagName) || '';
      if (['INPUT', 'SELECT', 'TEXTAREA', 'BUTTON'].includes(tag) || event.ctrlKey || event.metaKey || event.altKey) return;
      if (event.key === ' ') { event.preventDefault(); $('btn-play').click(); }
      if (event.key === 'ArrowRight' && !$('btn-step').disabled) { event.preventDefault(); $('btn-step').click(); }
      if (event.key === 'ArrowLeft' && !$('btn-step-back').disabled) { event.preventDefault(); $('btn-step-back').click(); }
      if (event.key === 'm') { event.preventDefault(); $('btn-mark').click(); }
    });
  }

  // ------------------------------------------------------------------------------------ marks

  // Marks (POST /api/marks, DELETE /api/marks/{frame}): ticks over the seek slider (a tap seeks there)
  // and the list in the Marks card. A mark is placed at the frame shown when the flag was pressed.
  function marksOf(s) {
    return Array.isArray(s.marks) ? s.marks : [];
  }

  function renderMarks(s) {
    const marks = marksOf(s);
    const key = `${s.num_frames}|${JSON.stringify(marks)}`;
    const ticks = $('seek-marks');
    if (ticks.dataset.key === key) return;
    ticks.dataset.key = key;
    const last = Math.max(s.num_frames - 1, 1);
    const label = (m) => `frame ${m.frame}${m.t_s === null || m.t_s === undefined ? '' : ` · ${m.t_s.toFixed(1)} s`}: ${m.text}`;
    const seek = (frame) => () => command('/api/seek', { frame }).catch(() => {});
    ticks.replaceChildren(...marks.map((m) => {
      const tick = document.createElement('button');
      tick.type = 'button';
      tick.style.left = `${(100 * m.frame) / last}%`;
      tick.title = label(m);
      tick.setAttribute('aria-label', `mark: ${label(m)}`);
      tick.onclick = seek(m.frame);
      return tick;
    }));
    $('marks-count').textContent = marks.length ? String(marks.length) : '';
    $('marks-list').replaceChildren(...marks.map((m) => {
      const li = document.createElement('li');
      const at = document.createElement('button');
      at.type = 'button';
      at.className = 'at';
      at.textContent = m.t_s === null || m.t_s === undefined ? `#${m.frame}` : `#${m.frame} ${m.t_s.toFixed(1)} s`;
      at.title = 'Go to this frame';
      at.onclick = seek(m.frame);
      const text = document.createElement('span');
      text.className = 'text';
      text.textContent = m.text;
      const remove = document.createElement('button');
      remove.type = 'button';
      remove.className = 'remove ghost';
      remove.textContent = '✕';
      remove.title = `Remove the marks at frame ${m.frame}`;
      remove.onclick = () => command(`/api/marks/${m.frame}`, undefined, 'DELETE').catch(() => {});
      li.append(at, text, remove);
      return li;
    }));
  }

  function bindMarks() {
    const form = $('mark-form');
    const open = () => {
      const s = ui.state;
      if (!s) return;
      form.dataset.frame = String(s.frame_index !== null ? s.frame_index : s.cursor_frame);
      $('mark-at').textContent = `frame ${form.dataset.frame}`;
      form.hidden = false;
      $('mark-text').focus();
    };
    const close = () => { form.hidden = true; $('mark-text').value = ''; };
    const submit = async (text) => {
      const body = { text: text.trim() || 'lost here', frame: Number(form.dataset.frame) };
      try {
        await command('/api/marks', body);
        close();
        toast(`Marked frame ${body.frame}: ${body.text}`, 'info');
      } catch (_) { /* the toast says why; the form stays for another try */ }
    };
    $('btn-mark').onclick = () => (form.hidden ? open() : close());
    $('btn-mark-card').onclick = open;
    $('mark-cancel').onclick = close;
    form.addEventListener('submit', (event) => { event.preventDefault(); submit($('mark-text').value); });
    for (const preset of form.querySelectorAll('[data-mark-text]')) preset.onclick = () => submit(preset.dataset.markText);
    form.addEventListener('keydown', (event) => { if (event.key === 'Escape') close(); });
  }

  // ------------------------------------------------------------------------------------ drawers

  // Below 1100 px (style.css) the controls, all panels and the plots are drawers; one open at a time.
  function bindDrawers() {
    const buttons = [...document.querySelectorAll('#dock [data-drawer]')];
    const show = (name) => {
      for (const b of buttons) {
        const on = b.dataset.drawer === name;
        document.body.classList.toggle(`show-${b.dataset.drawer}`, on);
        b.setAttribute('aria-expanded', String(on));
      }
      requestAnimationFrame(() => { drawPlots(); tickPanels(); });
    };
    for (const b of buttons) b.onclick = () => show(b.getAttribute('aria-expanded') === 'true' ? null : b.dataset.drawer);
    $('scrim').onclick = () => show(null);
  }

  // ------------------------------------------------------------------------------------ initialise

  function initFrame() {
    return document.querySelector('input[name="init-frame"]:checked').value;
  }

  function bindInit() {
    for (const radio of document.querySelectorAll('input[name="init-frame"]')) {
      radio.addEventListener('change', () => {
        const latlon = initFrame() === 'latlon';
        $('init-x-label').textContent = latlon ? 'Latitude (°)' : 'Easting (m)';
        $('init-y-label').textContent = latlon ? 'Longitude (°)' : 'Northing (m)';
        $('init-x').step = latlon ? '0.000001' : '0.01';
        $('init-y').step = latlon ? '0.000001' : '0.01';
        fillFromEstimate();
      });
    }
    $('init-from-estimate').onclick = fillFromEstimate;
    $('btn-init').onclick = () => {
      const a = Number($('init-x').value);
      const b = Number($('init-y').value);
      const theta = Number($('init-theta').value) / DEG;
      if ($('init-x').value === '' || $('init-y').value === '' || ![a, b, theta].every(Number.isFinite)) {
        toast('Initialise: enter both coordinates and the heading');
        return;
      }
      const latlon = initFrame() === 'latlon';
      command('/api/init', {
        // The API takes x = easting or longitude, y = northing or latitude.
        x: latlon ? b : a,
        y: latlon ? a : b,
        theta,
        frame: latlon ? 'latlon' : 'utm',
        sigma_xy_m: Number($('init-sigma-xy').value),
        sigma_yaw_rad: Number($('init-sigma-yaw').value) / DEG,
      });
    };
    bindGlobalRegion();
    $('btn-reset').onclick = () => command('/api/reset');
    // The spread is the filter's init_sigma_* parameters: the map's 2D Pose Estimate uses them too.
    $('init-sigma-xy').addEventListener('change', (event) => putParams({ init_sigma_xy_m: Number(event.target.value) }));
    $('init-sigma-yaw').addEventListener('change', (event) => putParams({ init_sigma_yaw_rad: Number(event.target.value) / DEG }));
  }

  // Global localise in a region (POST /api/global_localise; see docs/console.md): auto (no body), a
  // radius around a typed position, or a box the operator drags on the map (the map view's Search box
  // tool, armed through POST /api/region_tool; the map view submits the search on release).
  function bindGlobalRegion() {
    const choice = $('global-region');
    const show = () => {
      $('global-disc').hidden = choice.value !== 'disc';
      $('global-box-hint').hidden = choice.value !== 'box';
    };
    choice.addEventListener('change', () => {
      show();
      if (choice.value === 'disc' && $('global-centre').value.trim() === '') fillCentreFromClick(true);
    });
    show();
    $('global-from-click').onclick = () => fillCentreFromClick(false);
    $('btn-global').onclick = () => {
      if (choice.value === 'disc') {
        const body = discBody();
        if (body) command('/api/global_localise', body).catch(() => {}); // the toast shows the error
      } else if (choice.value === 'box') {
        api('POST', '/api/region_tool', { armed: true })
          .then(() => toast('Drag a box on the map: the search runs on release', 'info'))
          .catch(() => {});
      } else {
        command('/api/global_localise').catch(() => {});
      }
    };
  }

  // "E, N" (UTM m) or "lat, lon" (degrees: both within ±90 / ±180, which no UTM coordinate is).
  function discBody() {
    const parts = $('global-centre').value.split(/[\s,;]+/).filter((p) => p !== '').map(Number);
    const radius = Number($('global-radius').value);
    if (parts.length !== 2 || !parts.every(Number.isFinite) || $('global-radius').value === '' || !Number.isFinite(radius)) {
      toast('Global localise: enter the centre as "E, N" or "lat, lon", and the radius');
      return null;
    }
    const [a, b] = parts;
    const latlon = Math.abs(a) <= 90 && Math.abs(b) <= 180;
    // The API takes x = easting or longitude, y = northing or latitude.
    return latlon ? { region: 'disc', frame: 'latlon', x: b, y: a, radius_m: radius }
      : { region: 'disc', frame: 'utm', x: a, y: b, radius_m: radius };
  }

  async function fillCentreFromClick(quiet) {
    let tool;
    try {
      tool = await api('GET', '/api/region_tool');
    } catch (_) { return; }
    const click = tool && tool.last_click;
    if (click) $('global-centre').value = `${click.x.toFixed(2)}, ${click.y.toFixed(2)}`;
    else if (!quiet) toast('No click on the map yet', 'info');
  }

  function fillFromEstimate() {
    const s = ui.state;
    const pose = s && (s.estimate || s.gt);
    if (!pose) return;
    const latlon = initFrame() === 'latlon';
    if (latlon && s.estimate) {
      $('init-x').value = s.estimate.lat.toFixed(7);
      $('init-y').value = s.estimate.lon.toFixed(7);
    } else if (!latlon) {
      $('init-x').value = pose.x.toFixed(2);
      $('init-y').value = pose.y.toFixed(2);
    }
    $('init-theta').value = (pose.theta * DEG).toFixed(1);
  }

  // ------------------------------------------------------------------------------------ parameters

  // Sliders run over 0…1000; `log` maps that range logarithmically between min and max.
  const PARAMS = [
    { group: 'Likelihood' },
    { key: 'tau_s', name: 'τ_s', unit: 'temperature', min: 0.005, max: 2, log: true },
    { key: 'tau_alpha', name: 'τ_α', unit: 'σ² scale of α', min: 0.01, max: 5, log: true },
    { key: 'gamma', name: 'γ', unit: 'exponent of α', min: 0.25, max: 8, log: true },
    { group: 'Motion noise (× |u| per axis)' },
    { key: 'motion_noise_frac', index: 0, name: 'x', unit: 'fraction', min: 0, max: 0.5 },
    { key: 'motion_noise_frac', index: 1, name: 'y', unit: 'fraction', min: 0, max: 0.5 },
    { key: 'motion_noise_frac', index: 2, name: 'θ', unit: 'fraction', min: 0, max: 0.5 },
    { group: 'Particles and resampling' },
    { key: 'num_particles', name: 'N', unit: 'particles', min: 16, max: 4096, log: true, integer: true },
    { key: 'ess_threshold_frac', name: 'ESS threshold', unit: '× N', min: 0, max: 1 },
    { key: 'resample_jitter', index: 0, name: 'jitter x', unit: 'm', min: 0, max: 1 },
    { key: 'resample_jitter', index: 1, name: 'jitter y', unit: 'm', min: 0, max: 1 },
    { key: 'resample_jitter', index: 2, name: 'jitter θ', unit: 'rad', min: 0, max: 0.5 },
  ];

  function toSlider(p, value) {
    const v = Math.min(Math.max(value, p.min), p.max);
    const t = p.log ? Math.log(v / p.min) / Math.log(p.max / p.min) : (v - p.min) / (p.max - p.min);
    return Math.round(t * 1000);
  }

  function fromSlider(p, position) {
    const t = position / 1000;
    let v = p.log ? p.min * Math.pow(p.max / p.min, t) : p.min + t * (p.max - p.min);
    if (p.integer) return Math.round(v);
    const digits = Math.max(0, 2 - Math.floor(Math.log10(Math.max(Math.abs(v), 1e-9))));
    return Number(v.toFixed(Math.min(digits, 4)));
  }

  function paramValue(p) {
    const value = ui.params[p.key];
    return p.index === undefined ? value : value[p.index];
  }

  function formatParam(p, value) {
    if (p.integer) return String(Math.round(value));
    return Number(value).toPrecision(3).replace(/(\.\d*?)0+$/, '$1').replace(/\.$/, '');
  }

  function buildParams() {
    const box = $('params');
    for (const p of PARAMS) {
      if (p.group) {
        const g = document.createElement('div');
        g.className = 'param-group';
        g.textContent = p.group;
        box.append(g);
        continue;
      }
      const id = p.index === undefined ? p.key : `${p.key}-${p.index}`;
      const row = document.createElement('div');
      row.className = 'param';
      row.dataset.key = p.key;
      row.innerHTML = `<label class="name" for="slider-${id}"><b>${p.name}</b>${p.unit}</label>
        <input type="range" id="slider-${id}" min="0" max="1000" step="1" aria-label="${p.key}${p.index === undefined ? '' : `[${p.index}]`}">
        <input type="number" id="value-${id}" step="any" aria-label="${p.key} value">`;
      box.append(row);
      const slider = row.querySelector('input[type="range"]');
      const number = row.querySelector('input[type="number"]');
      p.slider = slider;
      p.number = number;
      p.row = row;
      slider.addEventListener('input', () => { number.value = formatParam(p, fromSlider(p, Number(slider.value))); });
      slider.addEventListener('change', () => sendParam(p, fromSlider(p, Number(slider.value))));
      number.addEventListener('change', () => {
        const value = Number(number.value);
        if (Number.isFinite(value)) sendParam(p, p.integer ? Math.round(value) : value);
      });
    }
  }

  function renderParams() {
    if (!ui.params) return;
    for (const p of PARAMS) {
      if (p.group) continue;
      const value = paramValue(p);
      if (document.activeElement === p.slider) continue; // being moved: its number shows the new value
      p.slider.value = String(toSlider(p, value));
      setUnlessFocused(p.number, formatParam(p, value));
    }
    setUnlessFocused($('init-sigma-xy'), formatParam({}, ui.params.init_sigma_xy_m));
    setUnlessFocused($('init-sigma-yaw'), (ui.params.init_sigma_yaw_rad * DEG).toFixed(1));
    fillWhatIf(false);
  }

  function sendParam(p, value) {
    if (p.index === undefined) {
      putParams({ [p.key]: value });
      return;
    }
    // A tuple is sent whole: start from what was last asked for, so quick edits of two of its
    // entries do not undo each other.
    const base = paramChanges.pending[p.key] || paramChanges.sent[p.key] || ui.params[p.key];
    const tuple = base.slice();
    tuple[p.index] = value;
    putParams({ [p.key]: tuple });
  }

  // One PUT at a time: changes made while one is on its way are merged into the next, so the
  // parameters end as the operator last set them even when requests would overtake each other.
  const paramChanges = { pending: {}, sent: {}, busy: false };

  async function putParams(values) {
    Object.assign(paramChanges.pending, values);
    if (paramChanges.busy) return;
    paramChanges.busy = true;
    while (Object.keys(paramChanges.pending).length) {
      paramChanges.sent = paramChanges.pending;
      paramChanges.pending = {};
      try {
        applyParams(await api('PUT', '/api/params', paramChanges.sent));
      } catch (_) {
        renderParams(); // back to the live values
      }
    }
    paramChanges.sent = {};
    paramChanges.busy = false;
  }

  function applyParams(data) {
    ui.params = data.params;
    ui.changed = new Set(data.changed);
    renderParams();
    for (const p of PARAMS) if (!p.group) p.row.classList.toggle('changed', ui.changed.has(p.key));
    $('params-changed').hidden = ui.changed.size === 0;
  }

  async function refreshChanged() {
    try {
      applyParams(await api('GET', '/api/params'));
    } catch (_) { /* shown by api() */ }
  }

  function bindParams() {
    $('btn-params-reset').onclick = async () => applyParams(await api('POST', '/api/params/reset'));
    $('btn-rerun').onclick = () => command('/api/rerun');
  }

  // ------------------------------------------------------------------------------------ what-if

  // What-if tuning (POST /api/whatif; app/console/session_whatif.py): a second parameter set run over
  // the current run's frames from the same start, by the same engine. The card's fields start at the
  // live values (an edited one keeps its value until "Use live values"); only fields that differ from
  // the live values are sent. The result line is the state's `whatif` summary; the per-frame curves
  // (GET /api/whatif) are fetched only when that summary changes, and overlaid on the ESS and error plots.
  const WHATIF_FIELDS = [...document.querySelectorAll('#whatif-card input[data-key]')];
  const WHATIF_NAMES = { tau_s: 'τ_s', num_particles: 'N', motion_noise_frac: 'motion noise', init_sigma_xy_m: 'σ xy',
    init_sigma_yaw_rad: 'σ θ' };

  function whatifLive(input) {
    const value = ui.params[input.dataset.key];
    const v = input.dataset.index === undefined ? value : value[Number(input.dataset.index)];
    return input.dataset.degrees ? v * DEG : v;
  }

  function formatWhatIf(input, value) {
    if (input.dataset.key === 'num_particles') return String(Math.round(value));
    return String(Number(Number(value).toPrecision(4)));
  }

  // Fields not edited (or edited back to the live value) show the live parameters; `all`: every field.
  function fillWhatIf(all) {
    if (!ui.params) return;
    for (const input of WHATIF_FIELDS) {
      const live = formatWhatIf(input, whatifLive(input));
      const edited = input.classList.contains('edited') && input.value !== live;
      input.dataset.live = live;
      if (all || (!edited && document.activeElement !== input)) input.value = live;
      input.classList.toggle('edited', input.value !== live);
    }
  }

  function whatifValues() {
    const values = {};
    for (const input of WHATIF_FIELDS) {
      if (input.value === input.dataset.live) continue;
      const raw = Number(input.value);
      if (input.value.trim() === '' || !Number.isFinite(raw)) {
        throw new Error(`What-if: ${input.closest('.field').querySelector('span').textContent} needs a number`);
      }
      const key = input.dataset.key;
      let value = input.dataset.degrees ? raw / DEG : raw;
      if (key === 'num_particles') value = Math.round(value);
      if (input.dataset.index === undefined) {
        values[key] = value;
      } else {
        const tuple = values[key] || ui.params[key].slice(); // the other entries: the exact live values
        tuple[Number(input.dataset.index)] = value;
        values[key] = tuple;
      }
    }
    return values;
  }

  // "τ_s 1 → 4" (from the live value, where it differs), "σ θ 5°", "motion noise 0.1, 0.1, 0.2".
  function describeChange(key, value) {
    const name = WHATIF_NAMES[key] || key;
    const one = (v) => (key === 'init_sigma_yaw_rad' ? `${Number((v * DEG).toPrecision(4))}°` : String(Number(Number(v).toPrecision(4))));
    const shown = (v) => (Array.isArray(v) ? v.map(one).join(', ') : one(v));
    const live = ui.params ? ui.params[key] : undefined;
    const differs = live !== undefined && JSON.stringify(live) !== JSON.stringify(value);
    return `${name} ${differs ? `${shown(live)} → ` : ''}${shown(value)}`;
  }

  // Both ATEs with as many decimals (2 to 4) as it takes to tell them apart.
  function formatAtes(a, b) {
    let digits = 2;
    while (digits < 4 && a !== null && b !== null && a !== b && a.toFixed(digits) === b.toFixed(digits)) digits += 1;
    return [fmt(a, digits, ' m'), fmt(b, digits, ' m')];
  }

  function whatifRunning(s) {
    return ui.whatifBusy || Boolean(s.progress && /^what-if/.test(s.message || ''));
  }

  function renderWhatIf(s) {
    if (!s) return;
    const running = whatifRunning(s);
    const w = s.whatif || null;
    const card = $('whatif-card');
    card.toggleAttribute('data-running', running);
    const run = $('btn-whatif');
    run.disabled = s.frame_index === null || running;
    run.textContent = !running ? 'Run what-if'
      : s.progress && /^what-if/.test(s.message || '') ? `Running… ${s.progress.done} / ${s.progress.total}` : 'Running…';
    run.title = s.frame_index === null ? 'Initialise first: a what-if runs over the frames since the initialisation'
      : 'Run these parameters over the frames since the initialisation, beside the current run';
    $('whatif-badge').hidden = !w;
    $('btn-whatif-apply').disabled = !w || running || Object.keys(w.changed).length === 0;
    $('btn-whatif-clear').disabled = !w || running;
    const exported = $('btn-whatif-export');
    exported.classList.toggle('disabled', !w || running);
    exported.setAttribute('aria-disabled', String(!w || running));
    exported.title = !w ? 'Run a what-if first'
      : w.winner === 'whatif' ? "The winner's parameters as a filter YAML: the what-if's (the lower ATE)"
        : `The winner's parameters as a filter YAML: the live ones (${w.winner ? 'the current run won' : 'no ground truth to judge'})`;

    const result = $('whatif-result');
    const key = `${running ? (s.message || 'running') : ''}|${JSON.stringify(w)}|${JSON.stringify(ui.params)}`;
    if (result.dataset.key === key) return;
    result.dataset.key = key;
    result.dataset.winner = w && w.winner ? w.winner : 'none';
    const lines = [];
    const line = (cls, text) => {
      const el = document.createElement('span');
      el.className = cls;
      el.textContent = text;
      return el;
    };
    if (running) lines.push(line('verdict whatif-text', s.progress ? `${s.message}…` : 'Running the what-if…'));
    if (w) {
      const changes = Object.entries(w.changed).map(([k, v]) => describeChange(k, v));
      lines.push(line('changes', changes.length ? changes.join(' · ') : 'no change: the live parameters'));
      const ate = document.createElement('span');
      ate.className = 'ates';
      const [ateWhatIf, ateCurrent] = formatAtes(w.ate_m, w.current_ate_m);
      const what = line(`ate whatif${w.winner === 'whatif' ? ' winner' : ''}`, `what-if ${ateWhatIf}`);
      what.id = 'whatif-ate';
      const now = line(`ate current${w.winner === 'current' ? ' winner' : ''}`, `current ${ateCurrent}`);
      now.id = 'whatif-current-ate';
      ate.append(`ATE over frames ${w.first_frame}–${w.last_frame}: `, what, ' vs ', now);
      lines.push(ate);
      lines.push(line('verdict', w.winner === 'whatif' ? 'The what-if wins.'
        : w.winner === 'current' ? 'The current parameters win.' : 'No ground truth on these frames: no winner.'));
    }
    result.replaceChildren(...lines);
    result.hidden = lines.length === 0;
  }

  // The per-frame curves of the what-if the state names; fetched once per what-if, not on every state.
  function syncWhatIf(s) {
    const key = s.whatif ? `${s.log_path}|${JSON.stringify(s.whatif)}` : null;
    if (key === ui.whatifKey) return;
    ui.whatifKey = key;
    if (!key) {
      ui.whatif = null;
      drawPlots();
      return;
    }
    fetchWhatIf(key);
  }

  async function fetchWhatIf(key) {
    try {
      const response = await fetch('/api/whatif');
      if (!response.ok) throw new Error(response.statusText);
      const run = await response.json();
      if (ui.whatifKey !== key) return; // another what-if (or none) since
      ui.whatif = run;
      drawPlots();
    } catch (_) {
      if (ui.whatifKey === key) ui.whatifKey = undefined; // the next state tries again
    }
  }

  function bindWhatIf() {
    for (const input of WHATIF_FIELDS) {
      input.addEventListener('input', () => input.classList.toggle('edited', input.value !== input.dataset.live));
      input.addEventListener('keydown', (event) => { if (event.key === 'Enter') $('btn-whatif').click(); });
    }
    $('btn-whatif-live').onclick = () => fillWhatIf(true);
    $('btn-whatif').onclick = async () => {
      let values;
      try {
        values = whatifValues();
      } catch (err) {
        toast(err.message);
        return;
      }
      ui.whatifBusy = true;
      renderWhatIf(ui.state);
      try {
        await command('/api/whatif', { values });
      } catch (_) { /* the toast says why */ } finally {
        ui.whatifBusy = false;
        renderWhatIf(ui.state);
      }
    };
    $('btn-whatif-apply').onclick = async () => {
      const w = ui.state && ui.state.whatif;
      if (!w || !Object.keys(w.changed).length) return;
      const what = Object.entries(w.changed).map(([k, v]) => describeChange(k, v)).join(' · ');
      try {
        applyParams(await api('PUT', '/api/params', w.changed));
        fillWhatIf(true);
        toast(`Applied the what-if: ${what} (from the next step)`, 'info');
      } catch (_) { /* shown by api() */ }
    };
    $('btn-whatif-clear').onclick = () => command('/api/whatif', undefined, 'DELETE').catch(() => {});
  }

  // ------------------------------------------------------------------------------------ logs

  async function loadLogs() {
    let data;
    try {
      data = await api('GET', '/api/logs');
    } catch (_) {
      return;
    }
    const select = $('log-select');
    const options = data.logs.map((log) => new Option(`${log.name}${log.split ? ` · ${log.split}` : ''}`, log.path));
    if (!options.length) options.push(new Option(data.current.split('/').pop(), ''));
    select.replaceChildren(...options);
    const current = data.logs.find((log) => data.current.endsWith(log.path));
    if (current) select.value = current.path;
    select.disabled = data.logs.length === 0;
    select.title = data.data_root ? `logs under ${data.data_root}` : 'start the console with a data root to open other logs';
    select.onchange = () => { if (select.value) command('/api/log', { path: select.value }); };
  }

  // ------------------------------------------------------------------------------------ panels

  // Each panel reloads when the state changed, at most at its rate and at most every twice its last
  // download time (a slow link gets fewer, never queued, images). Rates are kept in localStorage.
  const panels = [...document.querySelectorAll('img[data-panel]')].map((img) => ({
    img,
    name: img.dataset.panel,
    rateHz: PANEL_RATES_HZ[img.dataset.panel] ?? 1,
    started: -Infinity,  // when the last load started (ms)
    took: 0,             // how long the last load took (ms)
  }));

  function loadPanelRates() {
    let saved = {};
    try {
      saved = JSON.parse(localStorage.getItem('bevpf.panel_rates') || '{}');
    } catch (_) { /* ignore a bad entry */ }
    for (const p of panels) {
      const rate = Number(saved[p.name]);
      if (p.name in saved && (rate >= 0 || rate === Infinity)) p.rateHz = rate;
    }
  }

  function savePanelRates() {
    const rates = Object.fromEntries(panels.map((p) => [p.name, p.rateHz === Infinity ? 'Infinity' : p.rateHz]));
    try {
      localStorage.setItem('bevpf.panel_rates', JSON.stringify(rates));
    } catch (_) { /* private mode: not kept */ }
  }

  function buildPanelRates() {
    loadPanelRates();
    for (const p of panels) {
      const select = document.createElement('select');
      select.className = 'rate';
      select.title = 'How often this panel refreshes (fewer bytes over a slow link)';
      select.setAttribute('aria-label', `${p.name} refresh rate`);
      for (const [value, label] of PANEL_CHOICES) select.append(new Option(label, value));
      select.value = String(p.rateHz);
      select.addEventListener('change', () => {
        p.rateHz = Number(select.value);
        p.img.closest('.panel').classList.toggle('paused', p.rateHz === 0);
        savePanelRates();
        tickPanels();
      });
      p.img.closest('.panel').querySelector('figcaption').append(select);
      p.img.closest('.panel').classList.toggle('paused', p.rateHz === 0);
      p.img.addEventListener('load', () => panelDone(p));
      p.img.addEventListener('error', () => panelDone(p));
    }
    setInterval(tickPanels, 100);
  }

  function refreshPanels(version) {
    for (const p of panels) p.img.dataset.want = String(version);
    tickPanels();
  }

  function tickPanels() {
    const now = performance.now();
    for (const p of panels) {
      const { img } = p;
      if (img.dataset.loading || !img.dataset.want || img.dataset.want === img.dataset.shown) continue;
      if (!img.getClientRects().length) continue; // in a closed drawer: nothing to download

      if (p.rateHz === 0 && img.dataset.shown) continue; // off: keeps the image it has (or loads a first one)
      const period = Math.max(p.rateHz === Infinity ? 0 : 1000 / p.rateHz, 2 * p.took);
      if (now - p.started < period) continue;
      p.started = now;
      img.dataset.loading = img.dataset.want;
      img.src = `/api/panels/${p.name}.png?v=${img.dataset.want}`;
    }
  }

  function panelDone(p) {
    p.took = performance.now() - p.started;
    p.img.dataset.shown = p.img.dataset.loading;
    delete p.img.dataset.loading;
    tickPanels(); // a newer state may be due already
  }

  // ------------------------------------------------------------------------------------ plots

  // The plots' series grow from the readouts of each state; /api/history is fetched only when the
  // series cannot be continued (another log or initialisation, a jump back) or to fill frames the
  // stream skipped.
  const SERIES = ['ess', 'alpha', 'sigma2', 'error_m'];

  function plotState(s) {
    const key = `${s.log_path}#${s.init_frame}`;
    if (s.frame_index === null) {
      ui.history = { frame: [], t: [], ess: [], alpha: [], sigma2: [], error_m: [] };
      ui.historyKey = key;
      drawPlots();
      return;
    }
    const h = ui.history;
    if (!h || ui.historyKey !== key) {
      scheduleHistory(0);
      return;
    }
    const frames = h.frame;
    const last = frames.length ? frames[frames.length - 1] : null;
    if (last !== null && s.frame_index <= last) {
      const at = frames.lastIndexOf(s.frame_index);
      if (at < 0) {
        scheduleHistory(0);
        return;
      }
      for (const name of ['frame', 't', ...SERIES]) h[name].length = at; // a step back: the history is a prefix
    } else if (last !== null && s.frame_index > last + 1) {
      scheduleHistory(HISTORY_GAP_REFETCH_MS); // frames skipped (a seek, or a fast playback)
    }
    frames.push(s.frame_index);
    h.t.push(s.timestamp_s);
    for (const name of SERIES) h[name].push(s[name]);
    drawPlots();
  }

  function scheduleHistory(delayMs) {
    const due = performance.now() + delayMs;
    if (due >= ui.historyDue) return;
    clearTimeout(ui.historyTimer);
    ui.historyDue = due;
    ui.historyTimer = setTimeout(fetchHistory, delayMs);
  }

  async function fetchHistory() {
    ui.historyTimer = null;
    ui.historyDue = Infinity;
    if (ui.historyBusy) {
      scheduleHistory(200);
      return;
    }
    const s = ui.state;
    ui.historyBusy = true;
    try {
      const response = await fetch('/api/history');
      if (response.ok) {
        const h = await response.json();
        ui.history = Object.fromEntries(['frame', 't', ...SERIES].map((name) => [name, h[name]]));
        ui.historyKey = s ? `${s.log_path}#${s.init_frame}` : null;
        // States that arrived during the fetch continue the series (or re-schedule it).
        if (ui.state && ui.state !== s) plotState(ui.state);
        drawPlots();
      }
    } catch (_) { /* the next state retries */ } finally {
      ui.historyBusy = false;
    }
  }

  // `whatif`: the plot overlays the what-if run's series of that name (teal, WHATIF_COLOR) when there is one.
  const WHATIF_COLOR = '#2dd4bf';
  const PLOTS = [
    { id: 'plot-ess', key: 'ess', color: '#38bdf8', digits: 0, whatif: 'ess',
      range: (s, w) => [0, Math.max(s.num_particles, w ? w.numParticles : 0, 1)],
      ref: (s) => s.params.ess_threshold_frac * s.num_particles },
    { id: 'plot-alpha', key: 'alpha', color: '#a78bfa', digits: 3, range: () => [0, 1] },
    { id: 'plot-sigma2', key: 'sigma2', color: '#f59e0b', digits: 3, range: null },
    { id: 'plot-error', key: 'error_m', color: '#f472b6', digits: 2, unit: ' m', range: null, whatif: 'error_m' },
  ];

  function niceStep(span, count) {
    const raw = span / Math.max(count, 1);
    const power = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 5, 10]) if (m * power >= raw) return m * power;
    return 10 * power;
  }

  function drawPlots() {
    const h = ui.history;
    const s = ui.state;
    if (!h || !s) return;
    const t = h.t.map((v) => v - ui.t0);
    const w = whatifSeries();
    for (const plot of PLOTS) drawPlot(plot, t, h[plot.key], s, plot.whatif && w ? w : null);
  }

  // The what-if's series on the plots' time axis: its frames are the current run's (the same start), so
  // each takes its stamp from the history (frames the history no longer has, after a step back, are left out).
  function whatifSeries() {
    const w = ui.whatif;
    const h = ui.history;
    if (!w || !h) return null;
    const stamp = new Map();
    h.frame.forEach((f, i) => { if (h.t[i] !== null) stamp.set(f, h.t[i] - ui.t0); });
    const series = { t: [], ess: [], error_m: [], numParticles: w.params.num_particles };
    w.frames.forEach((f, i) => {
      if (!stamp.has(f)) return;
      series.t.push(stamp.get(f));
      series.ess.push(w.ess[i]);
      series.error_m.push(w.error_m[i]);
    });
    return series;
  }

  function drawPlot(plot, t, values, s, whatif) {
    const canvas = $(plot.id);
    const overlay = whatif ? whatif[plot.whatif] : null;
    const isValue = (v) => v !== null && v !== undefined && Number.isFinite(v);
    if (plot.whatif) { // what the page shows of the what-if, also while the plots' drawer is closed
      canvas.dataset.whatifPoints = String(overlay ? overlay.filter(isValue).length : 0);
      $(`${plot.id}-key`).hidden = !overlay;
    }
    const dpr = window.devicePixelRatio || 1;
    const width = canvas.clientWidth;
    const height = canvas.clientHeight;
    if (!width || !height) return;
    if (canvas.width !== Math.round(width * dpr) || canvas.height !== Math.round(height * dpr)) {
      canvas.width = Math.round(width * dpr);
      canvas.height = Math.round(height * dpr);
    }
    const ctx = canvas.getContext('2d');
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, width, height);
    const left = 36;
    const right = 8;
    const top = 6;
    const bottom = 16;
    const w = width - left - right;
    const hgt = height - top - bottom;
    const finite = values.filter((v) => v !== null && Number.isFinite(v));
    const both = overlay ? finite.concat(overlay.filter(isValue)) : finite;
    let [y0, y1] = plot.range ? plot.range(s, whatif) : [0, both.length ? Math.max(...both) * 1.1 : 1];
    if (!(y1 > y0)) y1 = y0 + 1;
    const x0 = t.length ? t[0] : 0;
    let x1 = t.length ? t[t.length - 1] : 1;
    if (!(x1 > x0)) x1 = x0 + 1;
    const X = (v) => left + ((v - x0) / (x1 - x0)) * w;
    const Y = (v) => top + hgt - ((v - y0) / (y1 - y0)) * hgt;

    ctx.font = '10px system-ui, sans-serif';
    ctx.fillStyle = '#8791a0';
    ctx.strokeStyle = '#232a33';
    ctx.lineWidth = 1;
    ctx.textAlign = 'right';
    ctx.textBaseline = 'middle';
    const ystep = niceStep(y1 - y0, 3);
    for (let v = Math.ceil(y0 / ystep) * ystep; v <= y1 + 1e-9; v += ystep) {
      const y = Math.round(Y(v)) + 0.5;
      ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(left + w, y); ctx.stroke();
      ctx.fillText(Number(v.toPrecision(6)).toString(), left - 4, y);
    }
    ctx.textAlign = 'center';
    ctx.textBaseline = 'top';
    const xstep = niceStep(x1 - x0, 4);
    for (let v = Math.ceil(x0 / xstep) * xstep; v <= x1 + 1e-9; v += xstep) {
      if (X(v) > left + 8) ctx.fillText(`${Number(v.toPrecision(6))}`, X(v), top + hgt + 3);
    }
    ctx.textAlign = 'left';
    ctx.fillText('t (s)', 2, top + hgt + 3);

    if (plot.ref) { // e.g. the ESS resampling threshold
      const y = Math.round(Y(plot.ref(s))) + 0.5;
      ctx.save();
      ctx.setLineDash([4, 3]);
      ctx.strokeStyle = '#5b6573';
      ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(left + w, y); ctx.stroke();
      ctx.restore();
    }

    const trace = (ts, vs, color) => {
      ctx.strokeStyle = color;
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      let drawing = false;
      for (let i = 0; i < vs.length; i++) {
        const v = vs[i];
        if (!isValue(v)) { drawing = false; continue; }
        const px = X(ts[i]);
        const py = Y(Math.min(Math.max(v, y0), y1));
        if (drawing) ctx.lineTo(px, py); else ctx.moveTo(px, py);
        drawing = true;
      }
      if (vs.length === 1 && isValue(vs[0])) ctx.arc(X(ts[0]), Y(vs[0]), 1.5, 0, 2 * Math.PI);
      ctx.stroke();
    };
    trace(t, values, plot.color);
    if (overlay) { // the what-if over the current run, dashed: where the two coincide both show
      ctx.save();
      ctx.setLineDash([5, 3]);
      trace(whatif.t, overlay, WHATIF_COLOR);
      ctx.restore();
    }

    const last = values.length ? values[values.length - 1] : null;
    const readout = $(`${plot.id}-value`);
    readout.textContent = last === null || last === undefined ? '–' : `${last.toFixed(plot.digits)}${plot.unit || ''}`;
    readout.style.color = plot.color;
  }

  window.addEventListener('resize', drawPlots);

  // ------------------------------------------------------------------------------------ link

  // What the page receives (bytes per channel over the last seconds), the API's round trip (a small GET
  // every PROBE_PERIOD_MS), and the map view's link as its iframe reports it; together they set the
  // "link degraded" badge.
  const link = {
    samples: [],          // [ms, channel, bytes]
    rtts: [],             // the last API round trips (ms)
    rttMs: null,          // their median
    apiDegraded: false,
    map: null,            // the map view's last report {degraded, rtt_ms, updates_per_s, max_rate_hz, at}
    mapReports: 0,        // how many it sent
    count(channel, bytes) {
      this.samples.push([performance.now(), channel, bytes]);
    },
  };

  function observeResources() {
    if (!('PerformanceObserver' in window)) return;
    const channelOf = (url) => {
      const path = new URL(url, location.href).pathname;
      if (path.startsWith('/api/panels/')) return 'panels';
      if (path.startsWith('/api/history') || path.startsWith('/api/whatif')) return 'plots';
      if (path.startsWith('/api/')) return 'api';
      return null; // the page's own files
    };
    new PerformanceObserver((list) => {
      for (const entry of list.getEntries()) {
        const channel = channelOf(entry.name);
        if (channel) link.count(channel, entry.transferSize || entry.encodedBodySize || 0);
      }
    }).observe({ type: 'resource', buffered: false });
    performance.setResourceTimingBufferSize(2000);
    setInterval(() => performance.clearResourceTimings(), 30000);
  }

  async function probeApi() {
    const started = performance.now();
    const abort = new AbortController();
    const timer = setTimeout(() => abort.abort(), PROBE_TIMEOUT_MS);
    try {
      const response = await fetch('/api/health', { cache: 'no-store', signal: abort.signal });
      await response.text();
      link.rtts.push(performance.now() - started);
      stream.httpOkAt = started;
      if (stream.down && !stream.socket) scheduleReconnect(0); // the console answers again: retry now
    } catch (_) {
      link.rtts.push(performance.now() - started); // no answer: at least this long
      stopPolling();
      linkLost('the console does not answer');
    } finally {
      clearTimeout(timer);
    }
    link.rtts = link.rtts.slice(-5); // the median of the last five: one slow answer (the page loading) is no trend
    const sorted = link.rtts.slice().sort((a, b) => a - b);
    link.rttMs = sorted[Math.floor(sorted.length / 2)];
    if (link.rttMs > DEGRADED_RTT_MS && link.rtts.length >= 3) link.apiDegraded = true;
    else if (link.rttMs < RECOVERED_RTT_MS) link.apiDegraded = false;
    renderLink();
  }

  function onMapReport(event) {
    // The map view (same origin, in the iframe) posts its link state; see app/console/scene.py.
    if (event.origin !== location.origin || event.source !== $('map').contentWindow) return;
    const d = event.data;
    if (!d || d.source !== 'bevpf-map') return;
    link.map = { ...d, at: performance.now() };
    link.mapReports += 1;
    renderLink();
  }

  function renderLink() {
    const now = performance.now();
    const windowMs = 5000;
    link.samples = link.samples.filter(([t]) => now - t <= windowMs);
    const kb = { state: 0, panels: 0, plots: 0, api: 0 };
    for (const [, channel, bytes] of link.samples) kb[channel] += bytes / 1000 / (windowMs / 1000);
    const total = Object.values(kb).reduce((a, b) => a + b, 0);
    $('link-received').textContent = `${total.toFixed(1)} KB/s`;
    $('link-received').title = `panels ${kb.panels.toFixed(1)} · state ${kb.state.toFixed(1)} · plots ${kb.plots.toFixed(1)} · `
      + `other API ${kb.api.toFixed(1)} KB/s, over the last ${windowMs / 1000} s (the map view's own traffic is not counted)`;
    $('link-breakdown').textContent = `panels ${kb.panels.toFixed(0)} · state ${kb.state.toFixed(0)} · plots ${kb.plots.toFixed(0)}`;
    $('link-rtt').textContent = link.rttMs === null ? '–' : `${link.rttMs.toFixed(0)} ms`;
    const map = link.map && now - link.map.at < 15000 ? link.map : null;
    $('link-map').textContent = map
      ? `lag ${map.rtt_ms === null ? '–' : `${map.rtt_ms.toFixed(0)} ms`} · ${map.updates_per_s.toFixed(1)} of ≤ ${map.max_rate_hz} updates/s`
        + (map.degraded ? ' · degraded' : '')
      : '–';
    const degraded = link.apiDegraded || Boolean(map && map.degraded);
    for (const id of ['link-badge', 'link-card-badge']) $(id).hidden = !degraded;
    $('link-badge').title = degraded
      ? `slow link: API round trip ${$('link-rtt').textContent}; map ${$('link-map').textContent} — fewer updates are sent`
      : '';
  }

  function bindLink() {
    observeResources();
    window.addEventListener('message', onMapReport);
    setInterval(probeApi, PROBE_PERIOD_MS); // the first after the page has loaded
    setInterval(renderLink, 1000);
    window.addEventListener('offline', () => linkLost('the browser is offline'));
    window.addEventListener('online', () => { if (stream.down && !stream.socket) scheduleReconnect(0); });
  }

  // ------------------------------------------------------------------------------------ start

  buildParams();
  buildPanelRates();
  bindLink();
  bindTransport();
  bindInit();
  bindParams();
  bindWhatIf();
  bindMarks();
  bindDrawers();
  loadLogs();
  fetch('/api/state').then((r) => (r.ok ? r.json() : null)).then((s) => {
    if (s) {
      onState(s);
      fillFromEstimate();
    }
  }).catch(() => startPolling());
  connect();
})();
