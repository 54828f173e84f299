// The review page (v2c_data/review/app.py serves it; the JSON API under /v2c/api holds every rule).
// One focus model: review keys act on the clip in view wherever focus is, except inside a text field
// (Esc leaves it). A focused button is never pressed by Enter or Space (Enter accepts, Space plays): a
// button is pressed by a click or by its own key. After every decision and every click focus returns to
// the clip (#v2c-stage). The preposition is keyboard-owned: ↑/↓ (or P) change it, letters stay hotkeys
// (no type-ahead). One request at a time: keys pressed while a save or a clip is in flight are ignored
// (said on the status line), never applied to another clip. Every decision carries its own id and the
// clip's own revision, and is kept (in this page and in localStorage) until the server confirms it: after a
// lost answer, a restart or a new login the page asks the server whether that id was stored, says which,
// and resends it with the same id when it was not (the server never stores an id twice).
(() => {
  'use strict';
  const API = '/v2c/api';
  const TEMPLATE = `
  <div class="v2c-top">
    <button id="v2c-drawer-button" tabindex="-1" title="filters, export and keys (/)">☰ Filters &amp; export (/)</button>
    <label>Reviewer <input id="v2c-reviewer" maxlength="100" autocomplete="off"></label>
    <span id="v2c-progress"></span>
    <span id="v2c-agreement" title="team review (click to refresh): double-reviewed clips, Cohen's kappa on actions, exact match on commands, clips waiting for adjudication"></span>
  </div>
  <div class="v2c-main">
    <div class="v2c-col">
      <div class="v2c-small" id="v2c-queue-info"></div>
      <div class="v2c-note-line" id="v2c-order-note"></div>
      <table id="v2c-queue"><colgroup><col class="v2c-q-clip"><col class="v2c-q-split"><col class="v2c-q-act">
        <col class="v2c-q-score"><col class="v2c-q-st"><col class="v2c-q-by"></colgroup>
        <thead><tr><th>clip</th><th>split</th><th title="action">act</th><th>score</th>
        <th title="status: — unreviewed, ok accepted, fix corrected, rej rejected, flag flagged, ! conflict">st</th>
        <th title="reviewer">by</th></tr></thead>
        <tbody></tbody></table>
      <div class="v2c-buttons"><button id="v2c-page-prev" tabindex="-1">◀ page</button>
        <button id="v2c-page-next" tabindex="-1">page ▶</button></div>
    </div>
    <div class="v2c-col">
      <div id="v2c-stage" tabindex="-1" aria-label="clip in view: review keys act here">
        <video id="v2c-video" muted loop autoplay playsinline preload="auto"></video>
        <canvas id="v2c-overlay"></canvas>
        <div id="v2c-novideo" class="v2c-hidden"></div>
      </div>
      <div id="v2c-timeline" title="keyframes (orange); click to seek"><div id="v2c-playhead"></div></div>
      <div class="v2c-small"><span id="v2c-rate">1.00</span>× · Space play · , . frame · [ ] speed ·
        <span id="v2c-frame"></span></div>
      <div class="v2c-strip" id="v2c-strip"></div>
      <div id="v2c-history"></div>
    </div>
    <div class="v2c-col" id="v2c-panel">
      <div><b id="v2c-clip"></b> · <span id="v2c-where"></span> · <span id="v2c-clip-status"></span></div>
      <div id="v2c-excluded" class="v2c-hidden"></div>
      <div class="v2c-cmd">Predicted: <b id="v2c-predicted"></b> <span class="v2c-small" id="v2c-score"></span></div>
      <div class="v2c-small" id="v2c-sources" title="where each proposed part comes from, and its score"></div>
      <div class="v2c-cmd">Label: <b id="v2c-label"></b> <span class="v2c-small" id="v2c-label-text"></span></div>
      <div id="v2c-team" class="v2c-hidden"></div>
      <div id="v2c-actions"></div>
      <div class="v2c-fields">
        <label>Object (O)<input id="v2c-object" maxlength="200" autocomplete="off" list="v2c-vocabulary"></label>
        <label id="v2c-preposition-label">Preposition<select id="v2c-preposition"></select></label>
        <label id="v2c-target-label">Target (T)<input id="v2c-target" maxlength="200" autocomplete="off" list="v2c-vocabulary"></label>
      </div>
      <datalist id="v2c-vocabulary"></datalist>
      <div class="v2c-small" id="v2c-dropped"></div>
      <div class="v2c-field">Command (composed by the grammar)<div id="v2c-command"></div></div>
      <label class="v2c-field">Note (N; flag reason, Enter flags)<input id="v2c-note" maxlength="2000" autocomplete="off"></label>
      <div class="v2c-buttons">
        <button id="v2c-accept" class="primary" data-kind="accept">Accept (Enter)</button>
        <button id="v2c-correct" data-kind="correct">Save correction (Ctrl+S)</button>
        <button id="v2c-reject" class="stop" data-kind="reject">Reject (R)</button>
        <button id="v2c-flag" data-kind="flag">Flag (F)</button>
        <button id="v2c-skip" data-kind="skip">Skip (S)</button>
        <button id="v2c-adjudicate" class="v2c-hidden" data-kind="adjudicate"
          title="record the fields shown as the clip's final decision">Adjudicate (A)</button>
      </div>
      <div class="v2c-buttons">
        <button id="v2c-undo" data-do="undo">Undo (Ctrl+Z)</button>
        <button id="v2c-previous" data-do="previous">◀ Previous (K)</button>
        <button id="v2c-next" data-do="next">Next (J) ▶</button>
      </div>
      <div id="v2c-status" role="status" aria-live="polite"></div>
      <div id="v2c-question" class="v2c-buttons v2c-hidden">
        <button id="v2c-confirm" class="primary" data-do="confirm">Save it (Enter)</button>
        <button id="v2c-edit" data-do="edit">Edit the name (Esc)</button>
      </div>
      <div id="v2c-notices"></div>
    </div>
    <div id="v2c-drawer" role="dialog" aria-label="filters and export">
      <b>Queue filters</b> <span class="v2c-small">(a filter changes the clip only when its value changes; Esc closes)</span>
      <label>Split<select data-filter="split"></select></label>
      <label>Action<select data-filter="primitive"></select></label>
      <label>Object set<select data-filter="object_set"></select></label>
      <label>Status or mode (second_review: your blind double reviews · adjudicate: to settle)<select data-filter="status"></select></label>
      <label>Order<select data-filter="order"></select></label>
      <label class="inline"><input type="checkbox" data-filter="disagree"> prediction disagrees with label</label>
      <b>Export ground truth</b>
      <label>Export name<input id="v2c-export-name" value="review" autocomplete="off"></label>
      <button id="v2c-export">Export</button>
      <div id="v2c-export-result" class="v2c-small"></div>
      <b>Keys</b>
      <table id="v2c-keys"></table>
    </div>
  </div>`;

  const $ = (id) => document.getElementById(id);
  const state = {
    cfg: null, view: null, busy: false, filters: {}, page: 1, rate: 1, action: null,
    askNew: null, askReplace: null, seenNotice: 0, composeSeq: 0, notices: [], pending: null,
    typed: {}, composed: null, flagAsked: false, learnMessage: undefined,
  };
  const timings = [];
  const statusLog = [];
  const captions = [];  // the captions drawn over the video last (text, box, colours): what the tests read
  window.v2c = {
    timings, state, statusLog, captions,
    ping: async () => { const t = performance.now(); await fetch(API + '/ping'); return performance.now() - t; },
  };

  const text = (el, value) => { el.textContent = value == null ? '' : String(value); };
  // The preposition select is keyboard-owned (see the top): it is no text field.
  const isTyping = (el) => !!el && (el.tagName === 'TEXTAREA' || el.isContentEditable ||
    (el.tagName === 'SELECT' && el.id !== 'v2c-preposition') ||
    (el.tagName === 'INPUT' && !['radio', 'checkbox', 'button', 'submit'].includes(el.type)));
  const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
  const SAVE_TIMEOUT_MS = 6000;  // a save unanswered this long: the page asks the server whether it was stored
  // Long ids show their distinguishing end ("…1019473"); the full text stays on hover.
  function fitTail(el, full) {
    text(el, full); el.title = full || '';
    if (!full || el.scrollWidth < el.clientWidth) return;  // strict: a fraction of a pixel too wide shows an ellipsis
    for (let n = full.length - 1; n > 2; n--) {
      el.textContent = '…' + full.slice(-n);
      if (el.scrollWidth < el.clientWidth) return;
    }
  }
  const newId = () => (crypto.randomUUID ? crypto.randomUUID()
    : `${Date.now()}-${Math.random().toString(16).slice(2)}`);
  const reviewer = () => $('v2c-reviewer').value.trim();
  const noticeKey = () => `v2c-seen-notice:${reviewer()}`;
  const pendingKey = () => `v2c-pending:${reviewer()}`;

  function setStatus(message, kind = '') {
    const el = $('v2c-status');
    text(el, message);
    el.className = kind;
    statusLog.push(message);
  }

  async function api(path, body, timeoutMs = 0) {
    const init = body === undefined ? {} : {
      method: 'POST', headers: {'Content-Type': 'application/json'}, body: JSON.stringify(body),
    };
    let timer = null;
    if (timeoutMs) { const abort = new AbortController(); init.signal = abort.signal;
      timer = setTimeout(() => abort.abort(), timeoutMs); }
    let response;
    try { response = await fetch(API + path, init); }  // a network error (or the timeout) throws: the caller says so
    finally { clearTimeout(timer); }
    let data = {};
    try { data = await response.json(); } catch (err) { data = {error: `the server answered ${response.status}`}; }
    return {ok: response.ok, status: response.status, data};
  }

  function common() {
    return {reviewer: reviewer(), filters: state.filters, seen_notice: state.seenNotice};
  }

  function focusStage() {
    if (document.activeElement && document.activeElement !== document.body) document.activeElement.blur();
    $('v2c-stage').focus({preventScroll: true});
  }

  // ---- showing a clip ----------------------------------------------------------------------------
  // keepFields: the same clip again (a save's answer after it was shown ahead): what the reviewer typed stays.
  function showView(view, keepFields = false) {
    const previous = state.view;
    state.view = view;
    if (state.askNew && state.askNew.clip !== view.clip) {  // a question belongs to its clip: moving away cancels it
      const asked = state.askNew.clip;
      closeQuestion();
      setStatus(`Not saved: the name question on ${asked} was cancelled when you moved to ${view.clip || 'no clip'}.`);
    }
    if (!view.clip) {
      text($('v2c-clip'), '—'); text($('v2c-where'), view.message || 'no clip');
      $('v2c-video').removeAttribute('src');
      return;
    }
    text($('v2c-clip'), view.clip);
    text($('v2c-where'), view.where);
    text($('v2c-clip-status'), view.blind ? 'second review (blind)' + (view.status !== 'second_review' ? ` · yours: ${view.status}` : '')
      : view.status + (view.revision ? ` (revision ${view.revision})` : ''));
    const ex = $('v2c-excluded');
    ex.classList.toggle('v2c-hidden', !view.excluded_reason);
    text(ex, view.excluded_reason ? `Excluded (${view.excluded_reason}): not in the default queue; accepting or ` +
      'correcting it re-includes it in the export, its split derived by the usual rules.' : '');
    const pred = view.predicted;
    text($('v2c-predicted'), pred ? (pred.command || '—') : '— (no prediction run for this clip)');
    let score = '';
    if (pred) {
      score = pred.score_note || '';  // the server's words for the number the uncertainty order sorts by (queue.py)
      if (pred.status && pred.status !== 'ok') score += ` · ${pred.status}${pred.detail ? ': ' + pred.detail : ''}`;
      const m = pred.model;  // the closed loop's model that proposed it (v2c learn; its scores are in the note)
      if (m) score += ` · proposed by the ${m.stale ? 'STALE ' : ''}${m.label}`;
    }
    text($('v2c-score'), score);
    showSources(pred);
    text($('v2c-label'), view.label.command || '—');
    text($('v2c-label-text'), view.label.text ? `“${view.label.text}”` : '');
    text($('v2c-order-note'), view.order_note || '');
    const f = view.fields;
    if (!keepFields) {
      setAction(f.action);
      $('v2c-object').value = f.object || '';
      $('v2c-preposition').value = f.preposition || '';
      $('v2c-target').value = f.target || '';
      $('v2c-note').value = '';
      state.typed = {};
      state.composed = null;
      showCommand(f.command, null, {});
      state.edited = false;
      markDropped();
    }
    showVideo(view, previous);
    showHistory(view.history, view.blind);
    showTeam(view);
    showStrip(view);
    history.replaceState(null, '', `?clip=${encodeURIComponent(view.clip)}`);
    $('v2c-stage').dataset.clip = view.clip;
  }

  function showVideo(view, previous) {
    const video = $('v2c-video');
    const none = $('v2c-novideo');
    if (view.video) {
      if (!previous || previous.video !== view.video) video.src = view.video;
      none.classList.add('v2c-hidden');
    } else {
      video.removeAttribute('src'); video.load();
      none.classList.remove('v2c-hidden');
      text(none, `No playable video for ${view.clip} (video_path: ${view.video_path || 'none'}).`);
    }
    video.defaultPlaybackRate = state.rate;
    video.playbackRate = state.rate;
    let pre = $('v2c-prefetch');
    if (view.next_video) {
      if (!pre) {
        pre = document.createElement('video');
        pre.id = 'v2c-prefetch'; pre.muted = true; pre.preload = 'auto'; pre.className = 'v2c-hidden';
        document.getElementById('v2c-root').appendChild(pre);
      }
      if (pre.getAttribute('src') !== view.next_video) pre.src = view.next_video;
    }
    drawMarks();
  }

  function drawMarks() {
    const line = $('v2c-timeline');
    line.querySelectorAll('.v2c-mark').forEach((m) => m.remove());
    const view = state.view;
    const video = $('v2c-video');
    if (!view || !view.clip) return;
    const duration = video.duration || (view.num_frames ? view.num_frames / view.fps : 0);
    if (!duration) return;
    for (const k of view.keyframes) {
      const mark = document.createElement('div');
      mark.className = 'v2c-mark';
      mark.title = `keyframe ${k.frame}`;
      mark.style.left = `${Math.min(100, 100 * (k.frame / view.fps) / duration)}%`;
      line.appendChild(mark);
    }
  }

  function showStrip(view) {
    const strip = $('v2c-strip');
    strip.replaceChildren();
    for (const sel of view.selections) {
      if (!sel.crop) continue;
      const img = document.createElement('img');
      img.src = sel.crop;
      img.alt = `${sel.role} crop`;
      img.title = `${sel.role}: ${sel.name || '?'}${sel.answer ? ` (“${sel.answer}”)` : ''} · frame ${sel.frame}`;
      strip.appendChild(img);
    }
  }

  function showHistory(rows, blind) {
    const box = $('v2c-history');
    box.replaceChildren();
    if (blind && !rows.length) { text(box, 'Blind second review: earlier decisions of this clip are hidden. Decide on your own.'); return; }
    if (blind) {
      const note = document.createElement('div');
      text(note, 'Blind second review: only your own decisions of this clip are shown; an adjudicator compares them.');
      box.appendChild(note);
    }
    if (!rows.length) { text(box, 'No decision yet.'); return; }
    const table = document.createElement('table');
    const head = table.insertRow();
    for (const h of ['rev', 'time (UTC)', 'reviewer', 'status', 'command', 'note', '']) {
      const th = document.createElement('th'); text(th, h); head.appendChild(th);
    }
    for (const d of rows) {
      const tr = table.insertRow();
      const who = d.author && d.author !== d.reviewer ? `${d.reviewer} (restores ${d.author})` : d.reviewer;
      const extra = [d.conflict ? 'conflict: saved from a stale view' : '', d.new_names && ['accepted', 'corrected', 'adjudicated'].includes(d.status) ? `new name: ${d.new_names}` : '',
        d.undoes ? `undoes ${d.undoes}` : ''].filter(Boolean).join(' · ');
      for (const v of [d.revision, d.created_at.slice(0, 19).replace('T', ' '), who, d.status, d.command, d.note, extra]) {
        text(tr.insertCell(), v);
      }
      if (d.conflict) tr.cells[6].className = 'v2c-conflict';
    }
    box.appendChild(table);
  }

  // The clip panel's team-review box: the blind notice, or (adjudicators) every judgement side by side.
  function showTeam(view) {
    const box = $('v2c-team');
    box.replaceChildren();
    const entry = view.adjudicate;
    box.classList.toggle('v2c-hidden', !view.blind && !entry);
    if (view.blind) { text(box, 'Second review (blind): the first decision is hidden; judge the clip yourself.'); return; }
    if (!entry) return;
    const title = document.createElement('div');
    text(title, `To adjudicate (${entry.reasons.join(', ')}): edit the fields to the right one, then A records it.`);
    box.appendChild(title);
    const table = document.createElement('table');
    for (const j of entry.judgements) {
      const tr = table.insertRow();
      for (const v of [j.reviewer, j.status, j.command || '—', `rev ${j.revision}`, (j.created_at || '').slice(0, 16).replace('T', ' ')]) {
        text(tr.insertCell(), v);
      }
    }
    box.appendChild(table);
  }

  function setAction(action) {
    state.action = action || null;
    state.edited = true;
    for (const b of $('v2c-actions').children) b.classList.toggle('on', b.dataset.action === state.action);
    markDropped();
  }

  // Where each proposed part comes from (the prediction run's sources: model, prior, label; a namer's
  // imagenet, coco, clip, vlm, learned...) and its score; a name the namer could not give shows as unknown.
  function showSources(pred) {
    const el = $('v2c-sources');
    el.replaceChildren();
    for (const p of (pred && pred.sources) || []) {
      if (el.childNodes.length) el.appendChild(document.createTextNode(' · '));
      const span = document.createElement('span');
      span.dataset.role = p.role;
      const from = [p.source, p.score != null ? p.score.toFixed(2) : null].filter((v) => v != null).join(' ');
      text(span, `${p.role}: ${p.unknown ? 'unknown' : p.name}${from ? ' · ' + from : ''}`);
      if (p.unknown) span.className = 'v2c-unknown';
      el.appendChild(span);
    }
  }

  const takesTarget = (action) => !!action && state.cfg.transfer_primitives.includes(action);

  // Fields the grammar leaves out of the command are greyed and say so (they are not sent unless typed: a
  // target typed for an action that takes none is asked about by the server). An empty preposition shows
  // the default the grammar will store.
  function markDropped() {
    if (!state.cfg) return;
    const action = state.action;
    const target = $('v2c-target').value.trim();
    const noTarget = !takesTarget(action);
    const noPrep = noTarget || !target;
    $('v2c-target-label').classList.toggle('v2c-dropped', noTarget && !!target);
    $('v2c-preposition-label').classList.toggle('v2c-dropped', noPrep && !!$('v2c-preposition').value);
    const said = [];
    if (noTarget && target) said.push(`${action || 'no action'} takes no target: “${target}” is not stored`);
    else if (noPrep && $('v2c-preposition').value) said.push(`no target: the preposition “${$('v2c-preposition').value}” is not stored`);
    text($('v2c-dropped'), said.join(' · '));
    const blank = $('v2c-preposition').options[0];
    const composed = state.composed && state.composed.key === JSON.stringify(currentFields()) ? state.composed : null;
    const fallback = !noPrep ? (composed && composed.preposition) || state.cfg.default_prepositions[action] : null;
    text(blank, fallback && !$('v2c-preposition').value ? `${fallback} (default)` : '—');
  }

  function showCommand(command, error, newNames, reduced) {
    const el = $('v2c-command');
    const names = Object.entries(newNames || {}).map(([role, n]) => `${role} “${n}”`).join(', ');
    const cut = Object.entries(reduced || {}).map(([role, r]) => `${role} stored as “${r.stored}”, without “${r.dropped.join(' ')}”`)
      .join(', ');
    text(el, error ? error : (command || '—') + (names ? `   (new name: ${names})` : '') + (cut ? `   (${cut})` : ''));
    el.classList.toggle('bad', !!error);
  }

  async function compose() {
    const view = state.view;
    if (!view || !view.clip) return;
    const seq = ++state.composeSeq;
    const fields = currentFields();
    try {
      const {data} = await api('/compose', {clip_id: view.clip, ...fields});
      if (seq === state.composeSeq && state.view === view) {
        state.composed = {key: JSON.stringify(fields), error: data.error, preposition: data.preposition,
          new_names: data.new_names, reduced: data.reduced};
        showCommand(data.command, data.error, data.new_names, data.reduced);
        markDropped();
      }
    } catch (err) { /* the next save says it */ }
  }

  // What is sent: a greyed target (the action takes none) only when it was typed, so the server asks about it.
  function currentFields() {
    const target = $('v2c-target').value;
    const sendTarget = takesTarget(state.action) || state.typed.target;
    return {action: state.action, object: $('v2c-object').value,
      preposition: sendTarget && target.trim() ? $('v2c-preposition').value || null : null,
      target: sendTarget ? target : null};
  }

  function showNotices(notices) {
    for (const n of notices || []) {
      state.seenNotice = Math.max(state.seenNotice, n.revision);
      state.notices.unshift(n.text);
    }
    if (notices && notices.length) localStorage.setItem(noticeKey(), String(state.seenNotice));
    const box = $('v2c-notices');
    box.replaceChildren();
    for (const t of state.notices.slice(0, 2)) { const d = document.createElement('div'); text(d, t); box.appendChild(d); }
  }

  function showProgress(p) {
    if (!p) return;
    const learned = p.learn ? `${p.learn.state}|${p.learn.message || ''}` : null;
    if (state.learnMessage !== undefined && learned && learned !== state.learnMessage && p.learn.message &&
        p.learn.state !== 'training') {  // a retrain just ended (or failed): said at once, and the list re-ranked
      state.notices.unshift(`${p.learn.state === 'failed' ? '⚠ ' : ''}${p.learn.message}`);
      showNotices([]);
      loadQueue();
    }
    state.learnMessage = learned;
    const by = Object.entries(p.by_status || {}).filter(([s, n]) => s !== 'unreviewed' && n).map(([s, n]) => `${s} ${n}`);
    const el = $('v2c-progress');
    text(el, `Reviewed ${p.reviewed.toLocaleString()} / ${p.total.toLocaleString()}` +
      (p.by_status ? ` (${by.join(' · ') || 'none yet'})` : '') + ` · you (${reviewer() || '?'}): ${p.you}` +
      (p.learn && p.learn.message ? ` · ${p.learn.state === 'failed' ? '⚠ ' : ''}${p.learn.message}` : ''));
    el.title = el.textContent;
  }

  // ---- requests ------------------------------------------------------------------------------------
  function ignored(what) {
    const el = $('v2c-status');
    const note = ` · ${what} ignored: still waiting for the server` +
      (state.pending ? ` to confirm ${state.pending.clip}` : '');
    if (!el.textContent.endsWith(note)) el.textContent += note;
    statusLog.push(note);
  }

  // One request; {ok, status, data} or {lost: message} (no answer: network error or timeout).
  async function request(path, body, timeoutMs = 0) {
    state.busy = true;
    state.sentAt = performance.now();
    try {
      return await api(path, body, timeoutMs);
    } catch (err) {
      return {lost: err.name === 'AbortError' ? `no answer in ${timeoutMs / 1000} s` : err.message};
    } finally {
      state.busy = false;
    }
  }

  function refused(data, status) {
    setStatus(`Refused: ${data.error || status}`, 'error');
    // a refused (or missing) name or note: focus goes to the field to fix, its text selected
    const field = /\b(object|target|note)\b/.exec((data.error || '').replace(/^clip \S+: /, ''));
    if (field) { const el = $(`v2c-${field[1]}`); el.focus(); el.select(); }
  }

  // The team-review summary: fetched on load, when the drawer opens, on a click, and once the keys pause after
  // saves (the server computes it once per journal revision), never as part of a save or during a burst.
  async function loadAgreement() {
    let answer;
    try { answer = await api(`/agreement?reviewer=${encodeURIComponent(reviewer())}`); } catch (err) { return; }
    if (!answer.ok) return;
    const a = answer.data;
    const num = (v) => (v == null ? '—' : v.toFixed(2));
    const kappa = num(a.kappa) + (a.kappa_low != null ? ` [${num(a.kappa_low)}, ${num(a.kappa_high)}]` : '');
    const el = $('v2c-agreement');
    text(el, `Team: ${a.double_reviewed} double-reviewed` +
      (a.withheld ? '' : ` · κ ${kappa} · exact ${num(a.exact_match)}`) + ` · ${a.adjudicate} to adjudicate`);
    el.title = `${el.textContent} (team review, click to refresh: double-reviewed clips, Cohen's kappa on actions, ` +
      'exact match on commands, clips waiting for adjudication)' + (a.withheld ? `; ${a.withheld}` : '');
  }

  function afterAnswer(data, saved) {
    showNotices(data.notices);
    showProgress(data.progress);
    clearTimeout(state.queueTimer);  // the list (and the team summary) follow once the keys pause
    state.queueTimer = setTimeout(() => { loadQueue(); if (saved && state.unsummed) { state.unsummed = false;
      loadAgreement(); } }, 700);
  }

  async function show(path, body, keyAt) {
    if (state.pending) { ignored('key'); return; }
    if (state.busy) { ignored('key'); return; }
    const answer = await request(path, {...common(), ...body});
    if (answer.lost) { setStatus(`The server did not answer (${answer.lost}): press the key again.`, 'error'); return false; }
    if (!answer.ok) { refused(answer.data, answer.status); return false; }
    const data = answer.data;
    const said = $('v2c-status');
    if (data.view.message) setStatus(data.view.message);
    else if (state.viewMessage && said.textContent === state.viewMessage) setStatus('');  // no stale "no clip matches"
    state.viewMessage = data.view.message || null;
    showView(data.view);
    record(keyAt, null);
    afterAnswer(data, false);
    return true;
  }

  function record(keyAt, savedAt, shownAt = null) {
    if (keyAt == null) return;
    timings.push({key: keyAt, handled: state.keyHandled, sent: state.sentAt, saved: savedAt,
      shown: shownAt ?? performance.now(), clip: state.view && state.view.clip});
  }

  // ---- decisions: kept until confirmed -------------------------------------------------------------
  function keepPending(p) {
    state.pending = p;
    try {
      if (p) localStorage.setItem(pendingKey(), JSON.stringify({id: p.id, clip: p.clip, kind: p.kind, body: p.body}));
      else localStorage.removeItem(pendingKey());
    } catch (err) { /* private mode: the page's own copy still holds it */ }
  }

  async function decide(kind, keyAt, confirmNew = false) {
    const view = state.view;
    if (state.pending) { ignored('key'); return; }
    if (state.busy) { ignored('key'); return; }
    if (!view || !view.clip) { setStatus('No clip in view: change the filters (/).', 'error'); return; }
    const fields = currentFields();
    const note = $('v2c-note').value;
    if (kind === 'flag' && !note.trim()) {
      $('v2c-note').focus();
      state.flagAsked = true;
      setStatus('Type what needs a second look, then Enter flags the clip (Esc: cancel).', 'ask');
      return;
    }
    state.flagAsked = false;
    closeQuestion();
    const payload = {kind, clip_id: view.clip, base_revision: view.revision ?? null, note: note || null, ...fields,
      confirm_new: confirmNew};
    const id = newId();
    keepPending({id, clip: view.clip, kind, view, body: {...common(), ...payload, decision_id: id},
      shown: {object: $('v2c-object').value, preposition: $('v2c-preposition').value, target: $('v2c-target').value,
        typed: {...state.typed}}});
    focusStage();
    // The clip after this one is shown at once (the server sent it ahead); the save is confirmed meanwhile, and
    // keys that decide or move wait for it. A save that fails brings this clip back and says why.
    // What the page can check is checked first: a decision that cannot be stored (no action, no object name,
    // fields the grammar refused) keeps its clip on screen while the server says why.
    const composed = state.composed && state.composed.key === JSON.stringify(fields) ? state.composed : null;
    const needsFields = ['accept', 'correct', 'adjudicate'].includes(kind);
    const savable = !needsFields || (fields.action && fields.object.trim() && !(composed && composed.error));
    // ... and one the server will ask about first (a typed target the action cannot take, a name the stored one
    // leaves words out of, a new name the clip did not propose) keeps it too, for the question
    const own = [view.fields.object, view.fields.target].filter(Boolean);
    const willAsk = needsFields && ((state.typed.target && fields.target && fields.target.trim() && !takesTarget(fields.action)) ||
      (composed && (Object.keys(composed.reduced || {}).length ||
        Object.values(composed.new_names || {}).some((n) => !own.includes(n)))));
    const ahead = savable && (!willAsk || confirmNew) && view.ahead && view.ahead.clip ? view.ahead : null;
    state.ahead = ahead ? {from: view.clip, to: ahead.clip, shownAt: null} : null;
    if (ahead) { showView(ahead); state.ahead.shownAt = performance.now(); }
    setStatus(`Saving ${kind} of ${view.clip}…` + (ahead ? ` (next: ${ahead.clip})` : ''), 'pending');
    await send(keyAt);
  }

  function bringBack(p) {  // the clip a save was about, on screen again (its save failed or waits), as it was typed
    if (state.ahead && p.view && state.view && state.view.clip !== p.clip) {
      showView(p.view, true);
      const b = p.body;
      const was = p.shown || b;
      $('v2c-object').value = was.object || '';
      $('v2c-preposition').value = was.preposition || '';
      $('v2c-target').value = was.target || '';
      state.typed = {...(was.typed || {})};
      setAction(b.action);
      $('v2c-note').value = b.note || '';
      state.edited = false;
      compose();
    }
    state.ahead = null;
  }

  // Send the pending decision (again: the same id); the answer is shown, or the page reconnects and asks.
  async function send(keyAt) {
    const p = state.pending;
    const answer = await request('/decide', {...p.body, seen_notice: state.seenNotice}, SAVE_TIMEOUT_MS);
    if (state.pending !== p) return;
    if (answer.lost || answer.status === 401 || answer.status >= 500) {
      const why = answer.lost ? `the server did not answer (${answer.lost})`
        : answer.status === 401 ? 'you are logged out' : `the server failed (${answer.status})`;
      bringBack(p);
      waitForServer(why);
      return;
    }
    keepPending(null);
    const {ok, status, data} = answer;
    if (!ok) {
      bringBack(p);
      if (status === 409 && (data.new_names || data.reduced)) { ask(p, data); return; }
      refused(data, status);
      return;
    }
    saved(data, keyAt);
  }

  function saved(data, keyAt, how = '') {
    const s = data.saved;
    state.unsummed = true;
    const ahead = state.ahead;
    state.ahead = null;
    setStatus(how + s.text + (s.conflict ? ` · ${s.conflict}` : ''), s.conflict ? 'error' : 'ok');
    const savedAt = performance.now();
    if (data.view) {
      if (data.view.message) $('v2c-status').textContent += ` · ${data.view.message}`;
      state.viewMessage = null;
      const same = ahead && state.view && data.view.clip === state.view.clip;
      if (ahead && !same) $('v2c-status').textContent += ` · the next clip is ${data.view.clip} (${ahead.to} was taken)`;
      showView(data.view, same && state.edited);  // the fresh view; what was typed on it meanwhile stays
      record(keyAt, savedAt, same ? ahead.shownAt : null);
      afterAnswer(data, true);
    }
    if (!ahead || !isTyping(document.activeElement)) focusStage();
  }

  // The server is gone (killed, stopped, restarting) or the login is: keep the decision, poll until the server
  // answers, ask it whether the decision's id was stored, say which, and resend it (same id) when it was not.
  async function waitForServer(why) {
    const p = state.pending;
    const tell = (extra) => setStatus(`Not confirmed yet: ${why}. Your ${p.kind} of ${p.clip} is kept (decision id ` +
      `${p.id.slice(0, 8)}) and sent again when the server is back; it is never stored twice.${extra}`, 'error');
    tell('');
    if (state.reconnecting) return;
    state.reconnecting = true;
    try {
      for (let attempt = 0; state.pending === p; attempt++) {
        await sleep(Math.min(4000, 500 + 250 * attempt));
        let asked;
        try { asked = await api('/decision', {reviewer: p.body.reviewer, decision_id: p.id}, SAVE_TIMEOUT_MS); }
        catch (err) { continue; }  // still gone
        if (asked.status === 401) {
          why = 'you are logged out'; tell(' Reload the page and log in: the page sends it after the login.'); continue;
        }
        if (!asked.ok) continue;  // starting up
        if (asked.data.saved) {  // it was stored before the answer was lost
          keepPending(null);
          const s = asked.data.saved;
          setStatus(`Saved before the connection was lost (the server confirmed decision ${p.id.slice(0, 8)} after ` +
            `reconnecting): ${s.text}`, 'ok');
          state.unsummed = true;
          const view = await request('/view', {...common(), clip_id: p.clip, step: 1});
          if (view.ok) { showView(view.data.view); afterAnswer(view.data, true); }
          focusStage();
          return;
        }
        setStatus(`Reconnected: the server has not stored ${p.clip} yet (the first send may still be queued there); ` +
          'sending it again with the same decision id, so it is stored once either way…');
        state.reconnecting = false;
        await send(null);
        const after = $('v2c-status').textContent;
        if (!state.pending && after.startsWith('Saved ')) setStatus(`Sent again after reconnecting: ${after}`, 'ok');
        return;
      }
    } finally {
      state.reconnecting = false;
    }
  }

  // A decision kept by an earlier page (a reload, a new login): ask the server about it before anything else.
  async function resumePending() {
    let p = null;
    try { p = JSON.parse(localStorage.getItem(pendingKey()) || 'null'); } catch (err) { p = null; }
    if (!p || !p.id || !p.body) return;
    state.pending = p;
    await waitForServer('this page was reloaded before the server confirmed it');
  }

  // ---- the name question ---------------------------------------------------------------------------
  function ask(p, data) {
    const names = Object.entries(data.new_names || {}).map(([r, n]) => `${r} “${n}” is not in annotations/objects.yaml`);
    const cut = Object.entries(data.reduced || {}).map(([r, x]) =>
      `${r} “${x.typed}” will be stored as “${x.stored}” (without “${x.dropped.join(' ')}”)`);
    const unused = Object.entries(data.unused || {}).map(([r, x]) =>
      `${x.action} takes no ${r}: “${x.typed}” will not be stored`);
    // the field the question is about (Esc or "Edit" goes back to it): the first role it names
    const roles = [...Object.keys(data.new_names || {}), ...Object.keys(data.reduced || {}), ...Object.keys(data.unused || {})];
    const field = roles.find((r) => r === 'object' || r === 'target') || 'object';
    state.askNew = {kind: p.kind, clip: p.clip, field};
    const what = names.length ? 'save it as a new name' : unused.length && !cut.length ? `save it without the ${field}` : 'save it so';
    const head = names.length ? 'New name: ' : unused.length && !cut.length ? 'Not in the command: ' : 'Check the name: ';
    setStatus(`${head}${[...names, ...cut, ...unused].join('; ')}. Enter: ${what} · Esc: go back and edit the ${field}.`, 'ask');
    text($('v2c-confirm'), names.length ? 'Save as a new name (Enter)'
      : unused.length && !cut.length ? `Save without the ${field} (Enter)` : 'Save as shown (Enter)');
    text($('v2c-edit'), `Edit the ${field} (Esc)`);
    $('v2c-question').classList.remove('v2c-hidden');
  }

  function closeQuestion() {
    state.askNew = null;
    $('v2c-question').classList.add('v2c-hidden');
  }

  function confirmQuestion(at) {
    const {kind, clip} = state.askNew;
    closeQuestion();
    if (!state.view || state.view.clip !== clip) { setStatus('Not saved: that question was about another clip.'); return; }
    decide(kind, at, true);
  }

  function editQuestion() {
    const field = (state.askNew && state.askNew.field) || 'object';
    closeQuestion();
    setStatus(`Not saved: edit the ${field} (Enter saves it, Esc leaves the field).`);
    const el = $(`v2c-${field}`); el.focus(); el.select();
  }

  function undo(keyAt) {
    if (state.pending) { ignored('undo'); return; }
    if (state.busy) { ignored('undo'); return; }
    closeQuestion();
    setStatus('Undoing your last decision…');
    request('/undo', {...common(), decision_id: newId()}).then((answer) => {
      if (answer.lost) { setStatus(`Undo: the server did not answer (${answer.lost}); press Ctrl+Z again.`, 'error'); return; }
      if (!answer.ok) { refused(answer.data, answer.status); return; }
      setStatus(answer.data.saved.text, 'ok');
      showView(answer.data.view);
      afterAnswer(answer.data, true);
      focusStage();
    });
  }

  function step(n, keyAt) {
    const view = state.view;
    return show('/view', {clip_id: view && view.clip ? view.clip : null, step: n}, keyAt);
  }

  // The queue's split column: short names that fit its width at 1024x640 (the full one on hover).
  const SPLIT_SHORT = {test_novel: 'novel', unlabelled: 'unlab.', excluded: 'excl.'};

  async function loadQueue() {
    const seq = (state.queueSeq = (state.queueSeq || 0) + 1);
    let answer;
    try { answer = await api('/queue', {filters: state.filters, page: state.page}); } catch (err) { return; }
    if (seq !== state.queueSeq || !answer.ok) return;
    const {rows, total, page, pages, order_note: note} = answer.data;
    state.page = page;
    text($('v2c-queue-info'), `page ${page} of ${pages.toLocaleString()} · ${total.toLocaleString()} clips`);
    text($('v2c-order-note'), note || '');
    const body = $('v2c-queue').tBodies[0];
    body.replaceChildren();
    for (const r of rows) {
      const tr = body.insertRow();
      tr.dataset.clip = r.clip_id;
      if (state.view && r.clip_id === state.view.clip) tr.className = 'here';
      const score = r.score != null ? r.score.toFixed(2) : (r.score_source === 'label' ? 'label' : '—');
      const short = {unreviewed: '—', accepted: 'ok', corrected: 'fix', rejected: 'rej', flagged: 'flag',
        adjudicated: 'adj', second_review: '2nd'};
      const status = (short[r.status] || r.status) + (r.conflict ? '!' : '');
      const cells = [r.clip_id, SPLIT_SHORT[r.split] || r.split || '',
        r.primitive, score, status, r.reviewer || ''];
      const scoreTitle = r.no_command ? `${score}: no command proposed, first in uncertainty order` :
        (r.score_source === 'label' ? 'copied from the label, not a confidence' : score);
      const titles = [r.clip_id, r.split, r.primitive, scoreTitle, r.status + (r.conflict ? ' (conflict)' : ''),
        r.reviewer];
      cells.forEach((v, i) => { const td = tr.insertCell(); text(td, v); td.title = titles[i] || ''; });
      fitTail(tr.cells[0], r.clip_id);  // neighbouring ids differ at their end: show it
      tr.cells[4].dataset.status = r.status;
    }
  }

  async function exportNow(replace) {
    const name = $('v2c-export-name').value.trim();
    const out = $('v2c-export-result');
    text(out, `Exporting ${name}…`);
    let answer;
    try { answer = await api('/export', {reviewer: reviewer(), name, replace}); } catch (err) {
      text(out, `Export failed: the server did not answer (${err.message})`); return;
    }
    if (answer.ok) {
      state.askReplace = null; text(out, answer.data.text); setStatus(answer.data.text, 'ok'); toggleDrawer(false);
      return;
    }
    if (answer.status === 409 && answer.data.exists) {
      state.askReplace = name;
      const message = `Export “${name}” exists. Enter: replace it · Esc: keep it (type another name).`;
      text(out, message); setStatus(message, 'ask');
      toggleDrawer(false);
      return;
    }
    text(out, `Refused: ${answer.data.error}`); setStatus(`Refused: ${answer.data.error}`, 'error');
  }

  // ---- filters -------------------------------------------------------------------------------------
  function readFilters() {
    const f = {};
    for (const el of document.querySelectorAll('#v2c-drawer [data-filter]')) {
      f[el.dataset.filter] = el.type === 'checkbox' ? el.checked : el.value;
    }
    return f;
  }

  // Applied once the filter stops moving (arrow keys through a select fire a change per value): one queue load.
  // Meanwhile the page counts as busy: the clip is about to change, so keys wait (and say so) instead of acting on it.
  function filtersChanged() {
    clearTimeout(state.filterTimer);
    state.filtering = true;
    state.busy = true;
    state.filterTimer = setTimeout(applyFilters, 300);
  }

  function applyFilters() {
    if (state.filtering) { state.filtering = false; state.busy = false; }
    const next = readFilters();
    if (JSON.stringify(next) === JSON.stringify(state.filters)) return;  // unchanged: the clip stays
    if (state.busy || state.pending) { state.filterTimer = setTimeout(applyFilters, 50); return; }  // after the answer in flight
    state.filtering = false;
    state.filters = next;
    state.page = 1;
    show('/view', {clip_id: null, step: 0}, null);
  }

  function toggleDrawer(open) {
    const drawer = $('v2c-drawer');
    const willOpen = open ?? !drawer.classList.contains('open');
    drawer.classList.toggle('open', willOpen);
    if (willOpen) { drawer.querySelector('select').focus(); loadAgreement(); } else focusStage();
  }

  // ---- keys ----------------------------------------------------------------------------------------
  function stepFrames(video, frames) {
    video.pause();
    const fps = (state.view && state.view.fps) || 12;
    video.currentTime = Math.max(0, Math.min(video.duration || 1e9, video.currentTime + frames / fps));
  }

  function changeSpeed(dir) {
    const speeds = state.cfg.speeds;
    const at = speeds.indexOf(state.rate);
    state.rate = speeds[Math.max(0, Math.min(speeds.length - 1, (at < 0 ? 2 : at) + dir))];
    const video = $('v2c-video');
    video.playbackRate = state.rate; video.defaultPlaybackRate = state.rate;
    text($('v2c-rate'), state.rate.toFixed(2));
    localStorage.setItem('v2c-rate', String(state.rate));
  }

  function buttonAction(button, at) {
    if (button.dataset.do === 'confirm') return state.askNew ? confirmQuestion(at) : null;
    if (button.dataset.do === 'edit') return editQuestion();
    if (button.dataset.kind) return decide(button.dataset.kind, at);
    if (button.dataset.do === 'undo') return undo(at);
    if (button.dataset.do === 'previous') return step(-1, at);
    if (button.dataset.do === 'next') return step(1, at);
    if (button.id === 'v2c-export') return exportNow(false);
    if (button.id === 'v2c-drawer-button') return toggleDrawer();
    if (button.dataset.action) { setAction(button.dataset.action); compose(); }
    if (button.id === 'v2c-page-prev') { state.page = Math.max(1, state.page - 1); loadQueue(); }
    if (button.id === 'v2c-page-next') { state.page += 1; loadQueue(); }
  }

  function cyclePreposition(dir) {
    const prep = $('v2c-preposition');
    const n = prep.options.length;
    prep.selectedIndex = (prep.selectedIndex + dir + n) % n;
    state.edited = true;
    markDropped();
    compose();
    setStatus(`Preposition: ${prep.options[prep.selectedIndex].text} (↑/↓ or P change it)`);
  }

  function onKey(e) {
    if (!state.cfg) return;
    state.keyHandled = performance.now();
    const k = e.key;
    const lower = k.length === 1 ? k.toLowerCase() : k;
    const mod = e.ctrlKey || e.metaKey;
    const t = e.target;
    const at = e.timeStamp;
    const inDrawer = t && t.closest && t.closest('#v2c-drawer');
    if (mod && lower === 's') { e.preventDefault(); decide('correct', at); return; }
    if (inDrawer) {
      if (k === 'Escape') { e.preventDefault(); toggleDrawer(false); }
      else if (k === 'Enter' && t.id === 'v2c-export-name') { e.preventDefault(); exportNow(false); }
      return;  // the drawer's controls work as usual
    }
    if (state.askReplace && !mod) {
      if (k === 'Enter') { e.preventDefault(); const name = state.askReplace; state.askReplace = null;
        $('v2c-export-name').value = name; exportNow(true); return; }
      if (k === 'Escape') { e.preventDefault(); state.askReplace = null; setStatus('Export kept: type another name.');
        return; }
    }
    if (state.askNew && !mod) {
      if (k === 'Escape') { e.preventDefault(); editQuestion(); return; }  // from anywhere: the question is closed
      if (k === 'Enter' && !isTyping(t)) { e.preventDefault(); confirmQuestion(at); return; }
    }
    if (isTyping(t)) {
      if (t.id === 'v2c-reviewer' && (k === 'Escape' || k === 'Enter')) { e.preventDefault(); nameEntered(); }
      else if (k === 'Escape') {
        e.preventDefault();
        if (t.id === 'v2c-note' && state.flagAsked) { state.flagAsked = false; setStatus('Flag cancelled: nothing saved.'); }
        focusStage();
      }
      else if (k === 'Enter' && t.id === 'v2c-note') { e.preventDefault(); decide('flag', at); }
      else if (k === 'Enter' && ['v2c-object', 'v2c-target'].includes(t.id)) { e.preventDefault(); decide('correct', at); }
      return;
    }
    if (mod && lower === 'z') { e.preventDefault(); undo(at); return; }
    if (mod && lower === 'a') { e.preventDefault(); return; }  // never select the whole page
    if (mod || e.altKey) return;
    if (t && t.id === 'v2c-preposition' && (k === 'ArrowUp' || k === 'ArrowDown')) {
      e.preventDefault(); cyclePreposition(k === 'ArrowDown' ? 1 : -1); return;
    }
    if (e.repeat) { e.preventDefault(); return; }  // a held key is one press
    const video = $('v2c-video');
    const digit = '1234567890'.indexOf(k);
    let handled = true;
    // Decision keys act on the clip wherever focus is: a focused button is not pressed by Enter or Space.
    if (k === 'Enter') decide('accept', at);
    else if (lower === 'r') decide('reject', at);
    else if (lower === 'f') decide('flag', at);
    else if (lower === 's') decide('skip', at);
    else if (lower === 'a') decide('adjudicate', at);
    else if (lower === 'j' || k === 'ArrowRight') step(1, at);
    else if (lower === 'k' || k === 'ArrowLeft') step(-1, at);
    else if (lower === 'o' || lower === 't') { const f = $(lower === 'o' ? 'v2c-object' : 'v2c-target'); f.focus(); f.select(); }
    else if (lower === 'n') $('v2c-note').focus();
    else if (lower === 'p') cyclePreposition(e.shiftKey ? -1 : 1);
    else if (k === '/') toggleDrawer(true);
    else if (digit >= 0) { setAction(state.cfg.primitives[digit]); compose(); }
    else if (k === ' ') { if (video.paused) video.play(); else video.pause(); }
    else if (k === ',') stepFrames(video, -1);
    else if (k === '.') stepFrames(video, 1);
    else if (k === '[') changeSpeed(-1);
    else if (k === ']') changeSpeed(1);
    else if (k === 'Escape') focusStage();
    else if (k === 'Tab' || k.length > 1) handled = false;  // Tab moves focus; Shift, F5... are the browser's
    else { setStatus(`Key “${k}” does nothing here (the keys: / opens the list).`); }
    if (handled || k.length === 1) e.preventDefault();  // no type-ahead in a select, no page find
  }

  function nameEntered() {
    focusStage();
    if (!reviewer()) { setStatus('Type your name in the Reviewer field (top left) first.', 'error'); return; }
    setStatus(`Reviewing as ${reviewer()}.`);
    loadAgreement();
    state.seenNotice = parseInt(localStorage.getItem(noticeKey()) || '0', 10) || 0;
    // the first clip no one else has open; or the clip in view again, now as this reviewer (their claim, and
    // what they may see of it: a blind second review hides its first decision)
    show('/view', {clip_id: state.view && state.view.clip ? state.view.clip : null, step: 0}, null);
  }

  // ---- overlay -----------------------------------------------------------------------------------
  function drawOverlay() {
    const canvas = $('v2c-overlay');
    const video = $('v2c-video');
    const view = state.view;
    // draw only when the frame, the clip or the size changed (the page stays idle while a frame is shown)
    const key = `${view && view.clip}|${Math.round(video.currentTime * ((view && view.fps) || 12))}|` +
      `${canvas.clientWidth}x${canvas.clientHeight}|${video.videoWidth}`;
    if (key === state.drawn) { requestAnimationFrame(drawOverlay); return; }
    state.drawn = key;
    if (canvas) {
      const w = canvas.clientWidth, h = canvas.clientHeight;
      if (canvas.width !== w) canvas.width = w;
      if (canvas.height !== h) canvas.height = h;
      const ctx = canvas.getContext('2d');
      ctx.clearRect(0, 0, w, h);
      captions.length = 0;
      if (view && view.clip && video.videoWidth) {
        const fps = view.fps || 12;
        const frame = Math.round(video.currentTime * fps);
        text($('v2c-frame'), `frame ${frame}`);
        const srcW = view.width || video.videoWidth, srcH = view.height || video.videoHeight;
        const scale = Math.min(w / video.videoWidth, h / video.videoHeight);
        const dx = (w - video.videoWidth * scale) / 2, dy = (h - video.videoHeight * scale) / 2;
        const sx = scale * video.videoWidth / srcW, sy = scale * video.videoHeight / srcH;
        for (const sel of view.selections) {
          if (sel.frame == null || Math.abs(sel.frame - frame) > 1) continue;
          const [x0, y0, x1, y1] = sel.xyxy;
          ctx.strokeStyle = sel.role === 'object' ? '#f43f5e' : '#22d3ee';
          ctx.lineWidth = 2;
          ctx.strokeRect(dx + x0 * sx, dy + y0 * sy, (x1 - x0) * sx, (y1 - y0) * sy);
          // the caption: bold white text on a solid chip of the box's colour, darkened (contrast >= 4.5 on any frame)
          const label = `${sel.role}: ${sel.unknown || !sel.name ? 'unknown' : sel.name}`;
          ctx.font = 'bold 14px system-ui, sans-serif';
          const tw = Math.ceil(ctx.measureText(label).width) + 8, th = 19;
          const cx = Math.max(0, Math.min(w - tw, dx + x0 * sx));
          let cy = dy + y0 * sy - th;
          if (cy < 0) cy = dy + y0 * sy;  // no room above the box: inside its top edge
          const bg = sel.role === 'object' ? '#9f1239' : '#155e75';
          ctx.fillStyle = bg;
          ctx.fillRect(cx, cy, tw, th);
          ctx.fillStyle = '#ffffff';
          ctx.textBaseline = 'middle';
          ctx.fillText(label, cx + 4, cy + th / 2 + 1);
          captions.push({text: label, x: cx, y: cy, w: tw, h: th, fg: '#ffffff', bg, font: ctx.font});
        }
        const duration = video.duration || 0;
        if (duration) $('v2c-playhead').style.left = `${100 * video.currentTime / duration}%`;
      }
    }
    requestAnimationFrame(drawOverlay);
  }

  // ---- start ---------------------------------------------------------------------------------------
  function fill(select, values, any) {
    select.replaceChildren();
    for (const v of (any ? ['any', ...values] : values)) {
      const o = document.createElement('option'); o.value = v === 'any' ? 'any' : v; text(o, v); select.appendChild(o);
    }
  }

  // With a background retrain (--learn-every), an idle page asks for the progress line every few seconds, so a
  // retrain's end ("model retrained ... queue re-ranked") shows when it happens, not at the next key.
  function pollProgress() {
    setInterval(async () => {
      if (state.busy || state.pending || document.hidden) return;
      let answer;
      try { answer = await api('/progress', {reviewer: reviewer()}); } catch (err) { return; }
      if (answer.ok && !state.busy) showProgress(answer.data.progress);
    }, state.cfg.poll_ms || 2000);
  }

  async function start(root) {
    root.innerHTML = TEMPLATE;
    let cfg;
    try {
      const answer = await api('/config');
      if (!answer.ok) throw new Error(answer.data.error || `status ${answer.status}`);
      cfg = answer.data;
    } catch (err) {
      setStatus(`The review server did not answer (${err.message}): reload the page.`, 'error'); return;
    }
    state.cfg = cfg;
    if (cfg.learn) pollProgress();
    $('v2c-adjudicate').classList.toggle('v2c-hidden', !cfg.adjudicator);
    $('v2c-agreement').addEventListener('click', loadAgreement);
    const actions = $('v2c-actions');
    cfg.primitives.forEach((a, i) => {
      const b = document.createElement('button');
      b.tabIndex = -1; b.dataset.action = a; text(b, `${(i + 1) % 10} ${a}`);
      actions.appendChild(b);
    });
    const prep = $('v2c-preposition');
    fill(prep, cfg.prepositions, false);
    prep.insertBefore(new Option('—', ''), prep.firstChild);
    const drawer = $('v2c-drawer');
    fill(drawer.querySelector('[data-filter=split]'), cfg.splits, true);
    fill(drawer.querySelector('[data-filter=primitive]'), cfg.primitives, true);
    fill(drawer.querySelector('[data-filter=object_set]'), cfg.object_sets, true);
    fill(drawer.querySelector('[data-filter=status]'), cfg.statuses, true);
    fill(drawer.querySelector('[data-filter=order]'), cfg.orders, false);
    for (const el of drawer.querySelectorAll('[data-filter]')) el.addEventListener('change', filtersChanged);
    const list = $('v2c-vocabulary');
    for (const name of cfg.vocabulary) { const o = document.createElement('option'); o.value = name; list.appendChild(o); }
    const keys = $('v2c-keys');
    for (const [k, v] of cfg.keys) { const tr = keys.insertRow(); const kb = document.createElement('kbd'); text(kb, k);
      tr.insertCell().appendChild(kb); text(tr.insertCell(), v); }
    state.filters = readFilters();
    const name = $('v2c-reviewer');
    if (cfg.reviewer_fixed) { name.value = cfg.reviewer || ''; name.readOnly = true; name.tabIndex = -1; }
    else name.value = localStorage.getItem('v2c-reviewer') || '';
    name.addEventListener('input', () => localStorage.setItem('v2c-reviewer', name.value.trim()));
    loadAgreement();  // as this reviewer: a blind second reviewer's summary leaves out their blind clips
    state.seenNotice = parseInt(localStorage.getItem(noticeKey()) || '0', 10) || 0;
    name.addEventListener('change', () => {
      state.seenNotice = parseInt(localStorage.getItem(noticeKey()) || '0', 10) || 0;
    });
    state.rate = parseFloat(localStorage.getItem('v2c-rate') || '1') || 1;
    text($('v2c-rate'), state.rate.toFixed(2));
    root.addEventListener('click', (e) => {
      const b = e.target.closest('button');
      const inDrawer = e.target.closest('#v2c-drawer');
      // after a click, focus goes back to the clip so the keys keep working (fields and the drawer keep theirs)
      if (b) { e.preventDefault(); if (!inDrawer) focusStage(); buttonAction(b, e.timeStamp); return; }
      const row = e.target.closest('#v2c-queue tbody tr');
      if (row) { focusStage(); show('/view', {clip_id: row.dataset.clip, step: 0}, null); return; }
      if (!inDrawer && !isTyping(e.target) && e.target.id !== 'v2c-preposition' && !e.target.closest('.v2c-top')) focusStage();
    });
    for (const id of ['v2c-object', 'v2c-target', 'v2c-note']) {
      $(id).addEventListener('input', () => {
        state.edited = true;
        if (id === 'v2c-note') return;
        state.typed[id.slice(4)] = true;  // typed by the reviewer (a typed target is always sent: see currentFields)
        markDropped();
        compose();
      });
    }
    // the preposition is keyboard-owned (↑/↓, P): a click opens it, typing in it never changes it
    prep.addEventListener('change', () => { markDropped(); compose(); });
    const video = $('v2c-video');
    video.addEventListener('loadedmetadata', () => { video.playbackRate = state.rate; drawMarks(); });
    $('v2c-timeline').addEventListener('click', (e) => {
      const box = e.currentTarget.getBoundingClientRect();
      if (video.duration) video.currentTime = video.duration * (e.clientX - box.left) / box.width;
    });
    document.addEventListener('keydown', onKey, true);
    requestAnimationFrame(drawOverlay);
    const wanted = new URLSearchParams(location.search).get('clip');
    let kept = null;
    try { kept = reviewer() ? JSON.parse(localStorage.getItem(pendingKey()) || 'null') : null; } catch (err) { kept = null; }
    if (kept && kept.clip) {  // a decision an earlier page did not get confirmed: its clip, then ask the server
      await show('/view', {clip_id: kept.clip, step: 0}, null);
      resumePending();
    } else if (reviewer() || wanted) {
      const found = await show('/view', {clip_id: wanted || null, step: 0}, null);
      if (wanted && found !== true) {  // a stale link: say so, then start at the queue's first clip
        const said = $('v2c-status').textContent;
        await show('/view', {clip_id: null, step: 0}, null);
        setStatus(said, 'error');
      }
    }
    if (!reviewer()) {
      const ask = 'Type your name in the Reviewer field (top left), then Enter.';
      const status = $('v2c-status');
      if (status.className === 'error') setStatus(`${status.textContent} · ${ask}`, 'error'); else setStatus(ask, 'ask');
      name.focus();
    } else focusStage();
    root.dataset.ready = '1';
  }

  const wait = setInterval(() => {
    const root = document.getElementById('v2c-root');
    if (root && !root.dataset.started) { root.dataset.started = '1'; clearInterval(wait); start(root); }
  }, 20);
})();
