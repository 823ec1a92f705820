/* FibVLA-serve live dashboard: polls api/dashboard once a second and draws it.
 * Vanilla JS, no dependencies, works offline. See docs/dashboard.md. */
(function () {
  'use strict';

  var POLL_MS = 1000;          // cadence while healthy
  var RETRY_MS = 2000;         // cadence while the server is down or erroring
  var TIMEOUT_MS = 4000;       // a poll with no answer by then counts as failed
  var STALE_AFTER_MS = 3500;   // no good update for this long: say "stale"
  var HINDSIGHT_MS = 1000;     // hindsight image refresh while shown
  var IDLE_MS = 10000;         // a session idle this long is dimmed in the table

  var STAGES = [
    ['total', 'Total'], ['queue', 'Queue'], ['preprocess', 'Preprocess'], ['vision', 'Vision'],
    ['prefix', 'Prefix'], ['denoise', 'Denoise'], ['round_trip', 'Round trip']
  ];
  var BREAKDOWN = ['queue', 'preprocess', 'vision', 'prefix', 'denoise'];
  var WINDOWS = [60, 300, 900];   // the server clamps ?window= to 10..900 s

  function $(id) { return document.getElementById(id); }
  function el(tag, cls, text) {
    var e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text != null) e.textContent = text;
    return e;
  }
  function setText(e, t) { if (e && e.textContent !== t) e.textContent = t; }
  function isNum(v) { return typeof v === 'number' && isFinite(v); }
  function arr(a) { return Array.isArray(a) ? a : []; }
  function obj(o) { return o && typeof o === 'object' ? o : {}; }
  var css = getComputedStyle(document.documentElement);
  function cssVar(name, fallback) { var v = css.getPropertyValue(name).trim(); return v || fallback; }

  // ---------- formatting ----------
  function trimZeros(s) { return s.indexOf('.') >= 0 ? s.replace(/\.?0+$/, '') : s; }
  function fmtMs(v) {
    if (!isNum(v)) return '—';
    var a = Math.abs(v);
    if (a < 1) return Math.round(v * 1000) + ' µs';
    if (a < 10) return v.toFixed(2) + ' ms';
    if (a < 100) return v.toFixed(1) + ' ms';
    if (a < 1000) return Math.round(v) + ' ms';
    return (v / 1000).toFixed(a < 10000 ? 2 : 1) + ' s';
  }
  // [number, unit] for the big cards
  function splitMs(v) {
    if (!isNum(v)) return ['—', ''];
    var s = fmtMs(v), i = s.lastIndexOf(' ');
    return [s.slice(0, i), s.slice(i + 1)];
  }
  function fmtRate(v) {
    if (!isNum(v)) return '—';
    return v >= 100 ? Math.round(v).toString() : v >= 10 ? v.toFixed(1) : v.toFixed(2);
  }
  function fmtPct(v, digits) {
    if (!isNum(v)) return '—';
    return (v * 100).toFixed(digits == null ? 1 : digits) + '%';
  }
  function fmtInt(v) {
    if (!isNum(v)) return '—';
    return Math.round(v).toLocaleString('en-US');
  }
  function fmtDur(ms) {
    if (!isNum(ms)) return '—';
    if (ms < 1000) return Math.round(ms) + ' ms';
    var s = ms / 1000;
    if (s < 10) return s.toFixed(1) + ' s';
    if (s < 60) return Math.round(s) + ' s';
    var m = Math.floor(s / 60);
    if (m < 60) return m + 'm ' + String(Math.floor(s % 60)).padStart(2, '0') + 's';
    var h = Math.floor(m / 60);
    if (h < 48) return h + 'h ' + String(m % 60).padStart(2, '0') + 'm';
    return Math.floor(h / 24) + 'd ' + (h % 24) + 'h';
  }
  function fmtBytes(b) {
    if (!isNum(b)) return '—';
    if (b < 1024) return b + ' B';
    if (b < 1048576) return (b / 1024).toFixed(1) + ' KiB';
    return (b / 1048576).toFixed(1) + ' MiB';
  }
  function fmtAgo(sec) {
    if (sec <= 0.5) return 'now';
    return '−' + (sec < 10 ? sec.toFixed(1) : Math.round(sec)) + 's';
  }

  // ---------- axis helpers ----------
  function niceStep(raw) {
    if (!(raw > 0)) return 1;
    var p = Math.pow(10, Math.floor(Math.log10(raw))), f = raw / p;
    return (f <= 1 ? 1 : f <= 2 ? 2 : f <= 2.5 ? 2.5 : f <= 5 ? 5 : 10) * p;
  }
  function decimalsFor(step) {
    var d = 0;
    while (d < 6 && Math.abs(Math.round(step * Math.pow(10, d)) - step * Math.pow(10, d)) > 1e-6) d++;
    return d;
  }
  // y tick formatter for millisecond axes: unit picked from the axis maximum
  function msAxis(max, step) {
    var unit = max < 1 ? 'µs' : max >= 1000 ? 's' : 'ms';
    var k = unit === 'µs' ? 1000 : unit === 's' ? 0.001 : 1;
    var d = decimalsFor(step * k);
    return function (v) { return v === 0 ? '0' : (v * k).toFixed(d) + ' ' + unit; };
  }
  function plainAxis(suffix) {
    return function (max, step) {
      var d = decimalsFor(step);
      return function (v) { return trimZeros(v.toFixed(d)) + (suffix || ''); };
    };
  }
  function pctAxis() { return function (v) { return Math.round(v * 100) + '%'; }; }

  var TIME_STEPS = [1, 2, 5, 10, 15, 30, 60, 120, 300, 600, 900, 1800, 3600];

  // ---------- chart ----------
  function Chart(canvas, legend, opts) {
    this.canvas = canvas;
    this.legendEl = legend;
    this.opts = opts;
    this.model = null;
    this.hoverX = null;
    this.legendItems = [];
    this.legendKey = '';
    var self = this;
    new ResizeObserver(function () { self.draw(); }).observe(canvas.parentNode);
    canvas.addEventListener('mousemove', function (ev) {
      var r = canvas.getBoundingClientRect();
      self.hoverX = ev.clientX - r.left;
      self.draw();
    });
    canvas.addEventListener('mouseleave', function () { self.hoverX = null; self.draw(); });
  }

  // model: {t: [ms], nowMs, windowS, series: [{key,label,color,values,dash,width,fill}],
  //         yMax (fixed), yMinMax (lower bound of max), refs: [{value,label,color}], empty: text}
  Chart.prototype.set = function (model) { this.model = model; this.draw(); };

  Chart.prototype.buildLegend = function (series) {
    var key = series.map(function (s) { return s.label + s.color + (s.dash ? 'd' : ''); }).join('|');
    if (key === this.legendKey || !this.legendEl) return;
    this.legendKey = key;
    this.legendEl.textContent = '';
    this.legendItems = [];
    var when = el('span', 'when', '');
    for (var i = 0; i < series.length; i++) {
      var s = series[i];
      var item = el('span', 'item');
      var sw = el('span', 'sw' + (s.dash ? ' dash' : ''));
      sw.style.borderTopColor = s.color;
      var val = el('span', 'val', '—');
      item.appendChild(sw); item.appendChild(el('span', null, s.label)); item.appendChild(val);
      this.legendEl.appendChild(item);
      this.legendItems.push(val);
    }
    this.legendEl.appendChild(when);
    this.legendWhen = when;
  };

  Chart.prototype.draw = function () {
    var c = this.canvas, m = this.model;
    var w = c.clientWidth, h = c.clientHeight;
    if (!w || !h) return;
    var dpr = window.devicePixelRatio || 1;
    var W = Math.round(w * dpr), H = Math.round(h * dpr);
    if (c.width !== W || c.height !== H) { c.width = W; c.height = H; }
    var g = c.getContext('2d');
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);
    if (!m) return;

    var o = this.opts;
    var series = m.series || [];
    this.buildLegend(series);
    var t = m.t || [];
    // right edge: now, or the end of a bin still in progress if that is later
    var lastT = t.length && isNum(t[t.length - 1]) ? t[t.length - 1] : -Infinity;
    var nowMs = Math.max(m.nowMs, Math.min(lastT, m.nowMs + 60000)), spanMs = m.windowS * 1000, t0 = nowMs - spanMs;

    // y range from visible data
    var max = 0;
    for (var si = 0; si < series.length; si++) {
      var vs = series[si].values || [];
      for (var i = 0; i < t.length; i++) {
        var v = vs[i];
        if (isNum(v) && t[i] >= t0 - 1) { if (v > max) max = v; }
      }
    }
    (m.refs || []).forEach(function (r) { if (isNum(r.value) && r.value > max) max = r.value; });
    var yMax;
    if (isNum(m.yMax)) yMax = m.yMax;
    else {
      yMax = Math.max(max * 1.12, m.yMinMax || 1e-9);
    }
    g.font = '11px ' + cssVar('--font', 'sans-serif');
    var plotH0 = h - 22 - 8;
    var nTicks = Math.max(2, Math.min(6, Math.floor(plotH0 / 34)));
    var step = niceStep(yMax / nTicks);
    if (o.integer) step = Math.max(1, Math.round(step));
    if (!isNum(m.yMax)) yMax = Math.ceil(yMax / step - 1e-9) * step;
    var fmt = (o.yAxis || plainAxis(''))(yMax, step);
    var ticks = [];
    var anyData = max > 0 || series.some(function (sr) { return (sr.values || []).some(isNum); });
    for (var tk = 0; tk * step <= yMax + step * 1e-6; tk++) ticks.push(tk * step);
    if (!anyData && !isNum(m.yMax)) ticks = [0];

    var labelW = 0;
    for (var k = 0; k < ticks.length; k++) labelW = Math.max(labelW, g.measureText(fmt(ticks[k])).width);
    var L = Math.ceil(labelW) + 10, R = 10, T = 8, B = 22;
    var pw = w - L - R, ph = h - T - B;
    if (pw < 20 || ph < 20) return;
    function X(ms) { return L + (ms - t0) / spanMs * pw; }
    function Y(v) { return T + ph - (v / yMax) * ph; }

    var gridC = cssVar('--grid', '#2a313b'), axisC = cssVar('--axis', '#3b4451');
    var textC = cssVar('--muted', '#a3acb9'), faintC = cssVar('--faint', '#8b95a3');

    // horizontal grid + y labels
    g.textAlign = 'right'; g.textBaseline = 'middle';
    for (k = 0; k < ticks.length; k++) {
      var y = Math.round(Y(ticks[k])) + 0.5;
      g.strokeStyle = k === 0 ? axisC : gridC; g.lineWidth = 1;
      g.beginPath(); g.moveTo(L, y); g.lineTo(L + pw, y); g.stroke();
      g.fillStyle = textC;
      g.fillText(fmt(ticks[k]), L - 6, Math.min(Math.max(y, T + 5), T + ph - 1));
    }
    // time axis: seconds ago
    var target = Math.max(2, Math.min(8, Math.floor(pw / 62)));
    var tstep = TIME_STEPS[TIME_STEPS.length - 1];
    for (k = 0; k < TIME_STEPS.length; k++) { if (m.windowS / TIME_STEPS[k] <= target) { tstep = TIME_STEPS[k]; break; } }
    var useMin = m.windowS > 600;
    g.textBaseline = 'top';
    for (var ago = 0; ago <= m.windowS + 1e-6; ago += tstep) {
      var x = Math.round(X(nowMs - ago * 1000)) + 0.5;
      g.strokeStyle = gridC;
      g.beginPath(); g.moveTo(x, T); g.lineTo(x, T + ph); g.stroke();
      var lab = ago === 0 ? 'now' : useMin ? '−' + trimZeros((ago / 60).toFixed(1)) + 'm' : '−' + ago + 's';
      g.fillStyle = textC;
      g.textAlign = ago === 0 ? 'right' : (x - L < 20 ? 'left' : 'center');
      g.fillText(lab, ago === 0 ? L + pw : x, T + ph + 5);
    }

    // reference lines (e.g. latency budget): line under the data, label on top of it
    var refs = (m.refs || []).filter(function (r) { return isNum(r.value); });
    refs.forEach(function (r) {
      var yy = Math.round(Y(r.value)) + 0.5;
      g.save(); g.setLineDash([4, 3]); g.strokeStyle = r.color || textC; g.lineWidth = 1.25;
      g.beginPath(); g.moveTo(L, yy); g.lineTo(L + pw, yy); g.stroke(); g.restore();
    });

    // series
    g.save();
    g.beginPath(); g.rect(L, T - 2, pw + 2, ph + 4); g.clip();
    var drawn = 0;
    for (si = 0; si < series.length; si++) {
      var s = series[si], vals = s.values || [];
      g.strokeStyle = s.color; g.fillStyle = s.color;
      g.lineWidth = s.width || 1.5; g.lineJoin = 'round'; g.lineCap = 'round';
      g.setLineDash(s.dash ? [5, 4] : []);
      // contiguous runs of non-null points; with more bins than pixels, bins sharing a
      // 2 px column are merged (max for latency so spikes survive, mean otherwise)
      var runs = [], run = null, agg = s.agg || o.agg || 'mean';
      var merge = t.length > pw / 2, bucket = null;
      var flush = function () {
        if (!bucket) return;
        if (!run) { run = []; runs.push(run); }
        var v = agg === 'max' ? bucket.max : bucket.sum / bucket.n;
        run.push([bucket.x / bucket.n, Y(Math.min(v, yMax))]);
        drawn++;
        bucket = null;
      };
      for (i = 0; i < t.length; i++) {
        var val = vals[i];
        if (!(t[i] >= t0 - spanMs * 0.02)) continue;
        var xx = X(t[i]);
        if (!isNum(val)) { flush(); run = null; continue; }
        var col = merge ? Math.floor((xx - L) / 2) : i;
        if (bucket && bucket.col !== col) flush();
        if (!bucket) bucket = { col: col, n: 0, sum: 0, max: -Infinity, x: 0 };
        bucket.n++; bucket.sum += val; bucket.x += xx; if (val > bucket.max) bucket.max = val;
      }
      flush();
      for (var ri = 0; ri < runs.length; ri++) {
        var pts = runs[ri];
        if (pts.length === 1) {
          g.beginPath(); g.arc(pts[0][0], pts[0][1], Math.max(2, g.lineWidth), 0, Math.PI * 2); g.fill();
          continue;
        }
        if (s.fill) {
          g.save(); g.globalAlpha = 0.13; g.beginPath(); g.moveTo(pts[0][0], Y(0));
          for (var p = 0; p < pts.length; p++) g.lineTo(pts[p][0], pts[p][1]);
          g.lineTo(pts[pts.length - 1][0], Y(0)); g.closePath(); g.fill(); g.restore();
        }
        g.beginPath(); g.moveTo(pts[0][0], pts[0][1]);
        for (p = 1; p < pts.length; p++) g.lineTo(pts[p][0], pts[p][1]);
        g.stroke();
      }
    }
    g.restore();
    g.setLineDash([]);

    refs.forEach(function (r) {
      var yy = Math.round(Y(r.value)), tw = g.measureText(r.label).width;
      g.fillStyle = cssVar('--panel', '#1a1e24');
      g.fillRect(L + pw - tw - 10, yy - 15, tw + 8, 14);
      g.fillStyle = r.color || textC; g.textAlign = 'right'; g.textBaseline = 'bottom';
      g.fillText(r.label, L + pw - 6, yy - 3);
    });

    if (drawn > 0) c.setAttribute('data-points', String(drawn));
    else c.removeAttribute('data-points');

    if (drawn === 0) {
      g.fillStyle = faintC; g.textAlign = 'center'; g.textBaseline = 'middle';
      g.font = '13px ' + cssVar('--font', 'sans-serif');
      g.fillText(m.empty || 'No data in this window', L + pw / 2, T + ph / 2);
    }

    // hover readout: nearest bin, values go into the legend
    var idx = -1;
    if (this.hoverX != null && this.hoverX >= L && this.hoverX <= L + pw && t.length) {
      var tm = t0 + (this.hoverX - L) / pw * spanMs, best = Infinity;
      for (i = 0; i < t.length; i++) {
        var d = Math.abs(t[i] - tm);
        if (d < best && t[i] >= t0) { best = d; idx = i; }
      }
    }
    if (idx >= 0) {
      var hx = Math.round(X(t[idx])) + 0.5;
      g.strokeStyle = textC; g.globalAlpha = 0.6;
      g.beginPath(); g.moveTo(hx, T); g.lineTo(hx, T + ph); g.stroke(); g.globalAlpha = 1;
      for (si = 0; si < series.length; si++) {
        var hv = (series[si].values || [])[idx];
        if (!isNum(hv)) continue;
        g.fillStyle = series[si].color; g.strokeStyle = cssVar('--panel', '#1a1e24'); g.lineWidth = 2;
        g.beginPath(); g.arc(hx, Y(Math.min(hv, yMax)), 3.5, 0, Math.PI * 2); g.fill(); g.stroke();
      }
    }
    this.updateLegend(idx);
  };

  Chart.prototype.updateLegend = function (idx) {
    var m = this.model, series = (m && m.series) || [];
    var fmtV = this.opts.fmt || String;
    var latestIdx = -1;
    for (var si = 0; si < series.length; si++) {
      var vs = series[si].values || [], v = null, at = idx;
      if (idx < 0) { // latest non-null
        for (var i = vs.length - 1; i >= 0; i--) if (isNum(vs[i])) { at = i; break; }
        if (at > latestIdx) latestIdx = at;
      }
      v = at >= 0 ? vs[at] : null;
      if (this.legendItems[si]) setText(this.legendItems[si], isNum(v) ? fmtV(v) : '—');
    }
    if (this.legendWhen) {
      var ref = idx >= 0 ? idx : latestIdx;
      var tt = m && m.t && ref >= 0 ? m.t[ref] : null;
      // the hovered bin's age; otherwise only say how old the latest value is when it is old
      var ageS = isNum(tt) ? (m.nowMs - tt) / 1000 : null;
      setText(this.legendWhen, ageS == null ? '' : idx >= 0 ? '@ ' + fmtAgo(ageS) : ageS > 10 ? 'at ' + fmtAgo(ageS) : '');
    }
  };

  // ---------- state ----------
  var params = new URLSearchParams(location.search);
  var state = {
    windowS: WINDOWS.indexOf(+params.get('window')) >= 0 ? +params.get('window') : 300,
    stage: STAGES.some(function (s) { return s[0] === params.get('stage'); }) ? params.get('stage') : 'total',
    budgetMs: isNum(+params.get('budget_ms')) && +params.get('budget_ms') > 0 ? +params.get('budget_ms') : null,
    data: null,
    receivedPerf: 0,
    lastOkPerf: 0,
    error: null,
    selected: null,
    userSelected: false,
    selectedLast: null,
    channel: '',
    inFlight: false,
    timer: null
  };

  // an API key given to the page as /?key=... is passed on to every API request
  // (the server accepts ?key= because <img> requests cannot carry headers)
  // (passed on as written: the server compares the raw ?key= text, undecoded)
  function rawQuery() { return location.search.replace(/^\?/, '').split('&').filter(Boolean); }
  var rawKey = rawQuery().filter(function (kv) { return kv.indexOf('key=') === 0; })[0];
  var keyParam = rawKey && rawKey.length > 4 ? '&' + rawKey : '';

  function serverNow() {
    if (!state.data) return Date.now();
    return (state.data.now_ms || Date.now()) + (performance.now() - state.receivedPerf);
  }
  function stale() {
    return !!state.data && (state.error != null || performance.now() - state.lastOkPerf > STALE_AFTER_MS);
  }

  function updateUrl() {
    // keep every other parameter (the key above all) byte for byte
    var q = rawQuery().filter(function (kv) { return !/^(window|stage)=/.test(kv); });
    if (state.windowS !== 300) q.push('window=' + state.windowS);
    if (state.stage !== 'total') q.push('stage=' + state.stage);
    history.replaceState(null, '', location.pathname + (q.length ? '?' + q.join('&') : '') + location.hash);
  }

  // ---------- charts setup ----------
  var charts = {
    latency: new Chart($('chart-latency'), $('legend-latency'), { yAxis: msAxis, fmt: fmtMs, agg: 'max' }),
    rate: new Chart($('chart-rate'), $('legend-rate'), { yAxis: plainAxis('/s'), fmt: function (v) { return fmtRate(v) + '/s'; } }),
    cache: new Chart($('chart-cache'), $('legend-cache'), { yAxis: pctAxis, fmt: function (v) { return fmtPct(v); } }),
    batch: new Chart($('chart-batch'), $('legend-batch'), { yAxis: plainAxis(''), integer: true, fmt: function (v) { return trimZeros(v.toFixed(1)); } })
  };

  // stage tabs
  var tabs = $('stage-tabs');
  STAGES.forEach(function (s) {
    var b = el('button');
    b.type = 'button';
    b.setAttribute('data-stage', s[0]);
    var chip = el('span', 'chip');
    chip.style.background = cssVar('--c-' + s[0], '#888');
    b.appendChild(chip); b.appendChild(document.createTextNode(s[1]));
    b.addEventListener('click', function () { setStage(s[0]); });
    tabs.appendChild(b);
  });
  function setStage(k) {
    state.stage = k;
    updateUrl();
    renderTabs();
    renderCharts();
  }
  function renderTabs() {
    tabs.querySelectorAll('button').forEach(function (b) {
      b.setAttribute('aria-pressed', String(b.getAttribute('data-stage') === state.stage));
    });
    var name = STAGES.filter(function (s) { return s[0] === state.stage; })[0][1].toLowerCase();
    setText($('lat-stage-name'), '· ' + name);
  }

  // window selector
  var seg = $('window-seg');
  seg.querySelectorAll('button').forEach(function (b) {
    b.addEventListener('click', function () {
      state.windowS = +b.getAttribute('data-window');
      updateUrl(); renderWindowSeg(); pollNow();
    });
  });
  function renderWindowSeg() {
    seg.querySelectorAll('button').forEach(function (b) {
      b.setAttribute('aria-pressed', String(+b.getAttribute('data-window') === state.windowS));
    });
  }

  // ---------- render ----------
  function latestIndex(values, t, nowMs, completeOnly) {
    for (var i = values.length - 1; i >= 0; i--) {
      if (completeOnly && t && isNum(t[i]) && t[i] > nowMs + 1) continue;
      if (isNum(values[i])) return i;
    }
    return -1;
  }
  function latestVal(values, t, nowMs, completeOnly) {
    var i = latestIndex(values, t, nowMs, completeOnly);
    return i >= 0 ? values[i] : null;
  }
  function pct(stage, p) { return arr(obj(obj(obj(obj(state.data).series).latency_ms)[stage])[p]); }

  function setBig(id, num, unit) {
    var e = $(id), key = num + '|' + unit;
    if (e.getAttribute('data-v') === key) return;
    e.setAttribute('data-v', key);
    e.textContent = num;
    if (unit) e.appendChild(el('span', 'unit', unit));
  }
  function setCardClass(id, cls) {
    var c = $(id);
    c.classList.toggle('warn', cls === 'warn');
    c.classList.toggle('bad', cls === 'bad');
  }

  function errLabel(e, short) {
    var k = e ? e.kind : '';
    return k === 'http' ? (short ? 'Error ' + e.status : 'Server error') : k === 'bad' ? 'Bad reply'
      : k === 'timeout' ? 'No answer' : short ? 'Unreachable' : 'Connection lost';
  }
  function renderStatus() {
    var d = state.data, st = $('status');
    var mode;
    if (!d) mode = state.error ? 'error' : 'connecting';
    else if (stale()) mode = state.error && (state.error.kind === 'http' || state.error.kind === 'bad') ? 'error' : 'stale';
    else mode = d.ready === false ? 'warming' : 'ok';
    if (st.getAttribute('data-state') !== mode) st.setAttribute('data-state', mode);
    document.getElementById('charts').classList.toggle('is-stale', mode === 'stale' || mode === 'error');

    var since = state.lastOkPerf ? (performance.now() - state.lastOkPerf) : null;
    var label, sub;
    if (mode === 'connecting') { label = 'Connecting'; sub = 'waiting for first update'; }
    else if (mode === 'ok') { label = 'Ready'; sub = isNum(d.uptime_s) ? 'up ' + fmtDur(d.uptime_s * 1000) : 'serving'; }
    else if (mode === 'warming') { label = 'Warming up'; sub = 'loading the model'; }
    else if (mode === 'error') {
      label = errLabel(state.error, true);
      sub = since != null ? 'no data for ' + fmtDur(since) : (state.error ? state.error.message : '');
    } else { label = 'Stale'; sub = since != null ? 'no data for ' + fmtDur(since) : 'no data'; }
    setText($('st-state'), label);
    $('st-state').classList.toggle('long', label.length > 8);
    setText($('st-state-sub'), sub);

    var title = mode === 'stale' || mode === 'error' ? '⚠ STALE · FibVLA-serve' : mode === 'warming' ? 'Warming up · FibVLA-serve' : 'FibVLA-serve';
    if (d && d.model && d.model.model && mode === 'ok') title = d.model.model + ' · FibVLA-serve';
    if (document.title !== title) document.title = title;

    // toast with the reason polling fails
    var toast = $('toast');
    if (state.error && (mode === 'stale' || mode === 'error' || !d)) {
      toast.textContent = '';
      toast.appendChild(el('b', null, errLabel(state.error, false)));
      toast.appendChild(document.createTextNode(' · ' + state.error.message + (d ? ' · showing data from ' + fmtDur(since) + ' ago · retrying' : ' · retrying')));
      toast.hidden = false;
    } else if (!toast.hidden) toast.hidden = true;

    var upd = $('updated');
    if (!state.lastOkPerf) setText(upd, state.error ? 'no data yet' : 'connecting…');
    else setText(upd, mode === 'stale' || mode === 'error' ? 'last update ' + fmtDur(since) + ' ago' : 'updated ' + new Date(d.now_ms || Date.now()).toLocaleTimeString('en-GB'));

    if (!d) return;
    var model = obj(d.model);
    setText($('version'), d.version ? 'v' + d.version : '');
    setText($('st-model'), model.model || '—');
    $('st-model').title = model.model || '';
    var bits = [];
    if (model.fusion) bits.push(model.fusion + ' fusion');
    if (model.sampling_scheme) bits.push(model.sampling_scheme);
    setText($('st-model-sub'), bits.join(' · ') || '—');
    var bits2 = [];
    if (isNum(model.execute_steps)) bits2.push('exec ' + model.execute_steps + (isNum(model.chunk_length) ? '/' + model.chunk_length : ''));
    if (Array.isArray(model.cameras)) bits2.push(model.cameras.length + (model.cameras.length === 1 ? ' cam ' : ' cams ') +
      (isNum(model.image_width) ? model.image_width + '×' + model.image_height : ''));
    setText($('st-model-sub2'), bits2.join(' · '));
    $('card-model').title = Object.keys(model).map(function (k) {
      var v = model[k]; return k + ': ' + (Array.isArray(v) ? v.join(', ') : v);
    }).join('\n');

    var s = obj(d.series), t = arr(s.t_ms), nowMs = d.now_ms;
    var ip50 = latestIndex(pct('total', 'p50'), t, nowMs, false);
    var p50 = ip50 >= 0 ? pct('total', 'p50')[ip50] : null;
    var p99 = latestVal(pct('total', 'p99'), t, nowMs, false);
    var sp = splitMs(p50); setBig('st-p50', sp[0], sp[1]);
    sp = splitMs(p99); setBig('st-p99', sp[0], sp[1]);
    var age = ip50 >= 0 && isNum(t[ip50]) ? (nowMs - t[ip50]) / 1000 : null;
    var ageTxt = age == null ? 'no requests' : age > 2 * (d.bin_s || 1) + 0.5 ? 'as of ' + fmtDur(age * 1000) + ' ago' : (isNum(d.bin_s) ? 'latest ' + d.bin_s + ' s bin' : 'latest bin');
    setText($('st-p50-sub'), ageTxt);
    setText($('st-p99-sub'), state.budgetMs ? 'budget ' + fmtMs(state.budgetMs) : ageTxt);
    setCardClass('card-p99', state.budgetMs && isNum(p99) && p99 > state.budgetMs ? 'warn' : '');

    var totals = obj(d.totals);
    var rate = latestVal(arr(s.requests_per_s), t, nowMs, true);
    setBig('st-rate', fmtRate(rate), isNum(rate) ? '/s' : '');
    setText($('st-rate-sub'), fmtInt(totals.requests) + ' total');

    var hit = latestVal(arr(s.cache_hit_rate), t, nowMs, true);
    var hTot = (totals.cache_hits || 0) + (totals.cache_misses || 0);
    var hitAll = hTot > 0 ? totals.cache_hits / hTot : null;
    var hv = isNum(hit) ? hit : hitAll;
    setBig('st-cache', isNum(hv) ? (hv * 100).toFixed(1) : '—', isNum(hv) ? '%' : '');
    setText($('st-cache-sub'), isNum(hitAll) ? 'all-time ' + fmtPct(hitAll) : 'no lookups yet');

    var err = latestVal(arr(s.errors_per_s), t, nowMs, true);
    setBig('st-err', fmtRate(err), isNum(err) ? '/s' : '');
    setText($('st-err-sub'), fmtInt(totals.errors) + ' total');
    setCardClass('card-err', isNum(err) && err > 0 ? 'bad' : '');

    var sessions = arr(d.sessions).filter(function (x) { return x && x.session_id != null; });
    setBig('st-sessions', String(sessions.length), '');
    var active = sessions.filter(function (x) { return isNum(x.idle_ms) && x.idle_ms < IDLE_MS; }).length;
    setText($('st-sessions-sub'), sessions.length ? active + ' active' : 'none connected');

    var q = latestVal(arr(s.queue_depth), t, nowMs, false);
    setBig('st-queue', isNum(q) ? trimZeros(q.toFixed(1)) : '—', '');
    setText($('st-queue-sub'), isNum(model.max_batch) ? 'max batch ' + model.max_batch : ' ');
    setCardClass('card-queue', isNum(q) && isNum(model.max_batch) && q > model.max_batch ? 'warn' : '');
  }

  function renderCharts() {
    var d = state.data;
    if (!d) return;
    var s = obj(d.series), t = arr(s.t_ms);
    var nowMs = serverNow();
    var windowS = isNum(d.window_s) && d.window_s > 0 ? d.window_s : state.windowS;
    var stageName = STAGES.filter(function (x) { return x[0] === state.stage; })[0][1];
    var empty = stale() ? 'No data (server not answering)' : 'No requests in this window';
    var refs = state.budgetMs && (state.stage === 'total' || state.stage === 'round_trip')
      ? [{ value: state.budgetMs, label: 'budget ' + fmtMs(state.budgetMs), color: cssVar('--c-budget') }] : [];
    charts.latency.set({
      t: t, nowMs: nowMs, windowS: windowS, empty: empty, yMinMax: 1, refs: refs,
      series: [
        { label: 'p50', color: cssVar('--c-p50'), values: pct(state.stage, 'p50'), width: 2 },
        { label: 'p95', color: cssVar('--c-p95'), values: pct(state.stage, 'p95'), width: 1.5 },
        { label: 'p99', color: cssVar('--c-p99'), values: pct(state.stage, 'p99'), width: 1.5, dash: true }
      ]
    });
    $('chart-latency').setAttribute('aria-label', stageName + ' latency p50/p95/p99 over the last ' + windowS + ' s');
    charts.rate.set({
      t: t, nowMs: nowMs, windowS: windowS, empty: empty, yMinMax: 1,
      series: [
        { label: 'requests', color: cssVar('--c-req'), values: arr(s.requests_per_s), width: 2, fill: true },
        { label: 'errors', color: cssVar('--c-err'), values: arr(s.errors_per_s), width: 1.5 }
      ]
    });
    charts.cache.set({
      t: t, nowMs: nowMs, windowS: windowS, empty: empty, yMax: 1,
      series: [{ label: 'hit rate', color: cssVar('--c-cache'), values: arr(s.cache_hit_rate), width: 2, fill: true }]
    });
    charts.batch.set({
      t: t, nowMs: nowMs, windowS: windowS, empty: empty, yMinMax: 1,
      series: [
        { label: 'batch size', color: cssVar('--c-batch'), values: arr(s.batch_size), width: 2 },
        { label: 'queue depth', color: cssVar('--c-queue-depth'), values: arr(s.queue_depth), width: 1.5, dash: true, agg: 'max' }
      ]
    });
    renderBreakdown(t, d.now_ms);
  }

  var bdBar = $('breakdown-bar'), bdLegend = $('breakdown-legend'), bdSegs = {}, bdVals = {};
  BREAKDOWN.forEach(function (k) {
    var sgm = el('span');
    sgm.style.background = cssVar('--c-' + k);
    sgm.style.flexGrow = '0';
    sgm.addEventListener('click', function () { setStage(k); });
    bdBar.appendChild(sgm); bdSegs[k] = sgm;
    var item = el('span', 'item');
    var chip = el('span', 'chip'); chip.style.background = cssVar('--c-' + k);
    var b = el('b', null, '—');
    item.appendChild(chip); item.appendChild(document.createTextNode(' ' + k + ' ')); item.appendChild(b);
    bdLegend.appendChild(item); bdVals[k] = b;
  });
  function renderBreakdown(t, nowMs) {
    var total = 0, vals = {};
    BREAKDOWN.forEach(function (k) {
      var v = latestVal(pct(k, 'p50'), t, nowMs, false);
      vals[k] = v; if (isNum(v) && v > 0) total += v;
    });
    BREAKDOWN.forEach(function (k) {
      var v = vals[k];
      bdSegs[k].style.flexGrow = total > 0 && isNum(v) ? String(Math.max(v, 0) / total) : '0';
      bdSegs[k].style.display = total > 0 && isNum(v) ? '' : 'none';
      bdSegs[k].title = k + ' p50 ' + fmtMs(v);
      setText(bdVals[k], total > 0 && isNum(v) ? fmtMs(v) + ' (' + Math.round(v / total * 100) + '%)' : '—');
    });
  }

  // ---------- sessions ----------
  var tbody = $('sessions-body');
  var rows = new Map();
  var COLS = ['id', 'client', 'instr', 'episode', 'step', 'req', 'hit', 'lat', 'idle'];
  var COL_CLASS = { client: 'client', instr: 'instr', episode: 'n ep', step: 'n', req: 'n', hit: 'n hits', lat: 'n', idle: 'n' };

  function makeRow(id) {
    var tr = el('tr', 'session');
    tr.setAttribute('data-testid', 'session-row');
    tr.setAttribute('data-session-id', id);
    tr.tabIndex = 0;
    tr.cells_ = {};
    COLS.forEach(function (c) {
      var td = el('td', COL_CLASS[c] || null);
      tr.appendChild(td); tr.cells_[c] = td;
    });
    tr.addEventListener('click', function () { select(id, true); });
    tr.addEventListener('keydown', function (ev) {
      if (ev.key === 'Enter' || ev.key === ' ') { ev.preventDefault(); select(id, true); }
    });
    return tr;
  }
  function renderSessions() {
    var d = state.data; if (!d) return;
    var list = arr(d.sessions).filter(function (x) { return x && x.session_id != null; });
    var seen = new Set();
    var placeholder = tbody.querySelector('tr.empty');
    if (list.length && placeholder) placeholder.remove();
    list.forEach(function (s, i) {
      var id = String(s.session_id);
      if (seen.has(id)) return;
      seen.add(id);
      if (id === state.selected) state.selectedLast = s;
      var tr = rows.get(id);
      if (!tr) { tr = makeRow(id); rows.set(id, tr); }
      if (tbody.children[i] !== tr) tbody.insertBefore(tr, tbody.children[i] || null);
      var c = tr.cells_;
      setText(c.id, id); c.id.className = 'mono';
      setText(c.client, s.client || '—');
      setText(c.instr, s.instruction || '—'); c.instr.title = s.instruction || '';
      setText(c.episode, isNum(s.episode) ? String(s.episode) : '—');
      setText(c.step, isNum(s.last_step) ? String(s.last_step) : '—');
      setText(c.req, fmtInt(s.requests));
      var ht = (s.cache_hits || 0) + (s.cache_misses || 0);
      setText(c.hit, ht > 0 ? fmtPct(s.cache_hits / ht) : '—');
      setText(c.lat, fmtMs(obj(s.last_timing).total_ms));
      setText(c.idle, fmtDur(s.idle_ms));
      tr.classList.toggle('idle', isNum(s.idle_ms) && s.idle_ms >= IDLE_MS);
      tr.setAttribute('aria-selected', String(state.selected === id));
    });
    rows.forEach(function (tr, id) {
      if (!seen.has(id)) { tr.remove(); rows.delete(id); }
    });
    if (!list.length && !tbody.querySelector('tr.empty')) {
      var e = el('tr', 'empty'), td = el('td', null, 'No active sessions. A client appears here after its first request.');
      td.colSpan = 9; e.appendChild(td); tbody.appendChild(e);
    } else if (!list.length) {
      setText(tbody.querySelector('tr.empty td'), 'No active sessions. A client appears here after its first request.');
    }
    setText($('sessions-count'), list.length ? '· ' + list.length : '');
    // select the first session until the user picks one
    if (!state.userSelected && list.length && (state.selected == null || !seen.has(state.selected))) {
      select(String(list[0].session_id), false);
    }
    renderDetail(seen);
  }

  function findSession(id) {
    return arr(obj(state.data).sessions).filter(function (x) { return x && String(x.session_id) === id; })[0];
  }
  function select(id, byUser) {
    if (byUser) state.userSelected = true;
    if (state.selected !== id) {
      state.selected = id;
      state.selectedLast = findSession(id) || null;
      hs.figs = {}; $('hs-figs').textContent = '';
    }
    rows.forEach(function (tr, rid) { tr.setAttribute('aria-selected', String(rid === id)); });
    renderDetail(null);
  }

  // hindsight images, one per camera, refreshed while shown
  var hs = { figs: {}, timer: null };
  function hsUrl(id, cam) {
    return 'api/sessions/' + encodeURIComponent(id) + '/hindsight.png?camera=' + encodeURIComponent(cam) + keyParam + '&t=' + Date.now();
  }
  function hsDisplaySize(boxEl) {
    var m = obj(obj(state.data).model);
    var w = m.image_width || 224, h = m.image_height || w, box = (boxEl && boxEl.clientWidth - 2) || 168;
    // whole-number upscaling keeps model pixels square; below 2x just fit the box
    var k = Math.floor(box / Math.max(w, h));
    if (k < 2) k = box / Math.max(w, h);
    return [Math.round(w * k), Math.round(h * k)];
  }
  function ensureFig(cam) {
    var f = hs.figs[cam];
    if (f) return f;
    var fig = el('figure', 'hs'), box = el('div', 'hs-box'), wait = el('div', 'hs-wait', 'no image yet');
    box.appendChild(wait);
    fig.appendChild(box); fig.appendChild(el('figcaption', null, cam));
    $('hs-figs').appendChild(fig);
    f = hs.figs[cam] = { fig: fig, box: box, wait: wait, img: null, loading: false, last: 0 };
    return f;
  }
  function refreshHindsight(s, force) {
    var cams = arr(s.cameras).length ? arr(s.cameras) : arr(obj(obj(state.data).model).cameras).slice(0, 1);
    // cameras with an image so far, if the server says (else: all of the session's cameras)
    var ready = Array.isArray(s.hindsight_cameras) ? s.hindsight_cameras : null;
    var now = performance.now();
    Object.keys(hs.figs).forEach(function (cam) {
      if (cams.indexOf(cam) < 0) { hs.figs[cam].fig.remove(); delete hs.figs[cam]; }
    });
    cams.forEach(function (cam) {
      var f = ensureFig(cam);
      if (!s.has_hindsight || (ready && ready.indexOf(cam) < 0)) { if (!f.img) setText(f.wait, 'no request yet'); return; }
      // after a failed load, retry every 5 s instead of every second
      var every = f.failed ? 5000 : HINDSIGHT_MS - 50;
      if (f.loading || ((!force || f.failed) && now - f.last < every)) return;
      f.loading = true; f.last = now;
      var img = new Image(), id = String(s.session_id);
      img.alt = 'hindsight image, camera ' + cam;
      img.decoding = 'async';
      img.onload = function () {
        f.loading = false; f.failed = false;
        if (state.selected !== id || hs.figs[cam] !== f) return;
        var sz = hsDisplaySize(f.box);
        var nw = img.naturalWidth, nh = img.naturalHeight;
        var k = Math.min(sz[0] / nw, sz[1] / nh);
        img.width = Math.round(nw * k); img.height = Math.round(nh * k);
        img.setAttribute('data-testid', 'hindsight');
        img.setAttribute('data-camera', cam);
        img.style.filter = state.channel ? 'url(#ch-' + state.channel + ')' : '';
        if (f.img) f.box.replaceChild(img, f.img); else { f.wait.remove(); f.box.appendChild(img); }
        f.img = img;
      };
      img.onerror = function () {
        f.loading = false; f.failed = true;
        if (!f.img) setText(f.wait, 'image unavailable');
      };
      img.src = hsUrl(id, cam);
    });
  }
  setInterval(function () {
    var s = state.selected != null && findSession(state.selected);
    if (s && !stale() && document.visibilityState !== 'hidden') refreshHindsight(s, false);
  }, 250);

  $('channel-seg').querySelectorAll('button').forEach(function (b) {
    b.addEventListener('click', function () {
      state.channel = b.getAttribute('data-ch');
      $('channel-seg').querySelectorAll('button').forEach(function (x) {
        x.setAttribute('aria-pressed', String(x === b));
      });
      Object.keys(hs.figs).forEach(function (cam) {
        var f = hs.figs[cam];
        if (f.img) f.img.style.filter = state.channel ? 'url(#ch-' + state.channel + ')' : '';
      });
    });
  });

  function kv(dl, pairs) {
    // rebuild only when the set of keys changes; otherwise update text in place
    var keys = pairs.map(function (p) { return p[0]; }).join('|');
    if (dl.getAttribute('data-keys') !== keys) {
      dl.setAttribute('data-keys', keys);
      dl.textContent = '';
      pairs.forEach(function (p) { dl.appendChild(el('dt', null, p[0])); dl.appendChild(el('dd')); });
    }
    var dds = dl.querySelectorAll('dd');
    pairs.forEach(function (p, i) { setText(dds[i], p[1]); dds[i].title = p[1]; });
  }

  function renderDetail(seen) {
    var id = state.selected;
    var body = $('detail-body'), empty = $('detail-empty');
    if (id == null) {
      body.hidden = true; empty.hidden = false;
      setText(empty, state.data && arr(state.data.sessions).length ? 'Select a session in the table.' : 'No session selected.');
      setText($('detail-title'), 'Session'); setText($('detail-sub'), '');
      return;
    }
    var s = findSession(id);
    var gone = !s;
    if (!s && state.selectedLast && String(state.selectedLast.session_id) === id) s = state.selectedLast;
    if (!s) { body.hidden = true; empty.hidden = false; setText(empty, 'Session ' + id + ' not found.'); return; }
    body.hidden = false; empty.hidden = true;
    body.classList.toggle('gone', gone);
    var g = $('detail-gone');
    g.hidden = !gone;
    if (gone) setText(g, 'This session has ended or was evicted; showing its last known state.');
    setText($('detail-title'), 'Session ' + id);
    setText($('detail-sub'), (s.client || '') + (isNum(s.idle_ms) ? ' · idle ' + fmtDur(s.idle_ms) : ''));
    setText($('detail-instr'), s.instruction ? '“' + s.instruction + '”' : '(no instruction)');
    var lt = obj(s.last_timing);
    var ht = (s.cache_hits || 0) + (s.cache_misses || 0);
    kv($('detail-kv'), [
      ['episode', (isNum(s.episode) ? s.episode : '—') + (isNum(s.episode_start) ? ' (from step ' + s.episode_start + ')' : '')],
      ['steps', 'last ' + (isNum(s.last_step) ? s.last_step : '—') + ' · next ' + (isNum(s.next_step) ? s.next_step : '—')],
      ['steps seen', fmtInt(s.steps_seen)],
      ['requests', fmtInt(s.requests) + (isNum(s.aligned_requests) ? ' (' + fmtInt(s.aligned_requests) + ' aligned)' : '')],
      ['execute steps', isNum(s.execute_steps) ? String(s.execute_steps) : '—'],
      ['cache hit/miss', fmtInt(s.cache_hits) + ' / ' + fmtInt(s.cache_misses) + (ht ? ' (' + fmtPct(s.cache_hits / ht) + ')' : '')],
      ['frames held', fmtInt(s.frames_held) + ' · ' + fmtBytes(s.bytes_held)],
      ['cameras', arr(s.cameras).join(', ') || '—'],
      ['last total', fmtMs(lt.total_ms)],
      ['batch size', isNum(lt.batch_size) ? String(lt.batch_size) : '—'],
      ['vision', fmtMs(lt.vision_ms)],
      ['prefix', fmtMs(lt.prefix_ms)],
      ['denoise', fmtMs(lt.denoise_ms)],
      ['queue · prep', fmtMs(lt.queue_ms) + ' · ' + fmtMs(lt.preprocess_ms)]
    ]);
    if (!gone && seen !== undefined) refreshHindsight(s, seen === null);
  }

  // ---------- polling ----------
  function pollNow() {
    if (state.timer) { clearTimeout(state.timer); state.timer = null; }
    if (state.inFlight) { state.again = true; return; }
    poll();
  }
  function poll() {
    state.inFlight = true;
    var started = performance.now();
    var ctrl = window.AbortController ? new AbortController() : null;
    var to = setTimeout(function () { if (ctrl) ctrl.abort(); }, TIMEOUT_MS);
    var status = 0;
    fetch('api/dashboard?window=' + state.windowS + keyParam, {
      cache: 'no-store', headers: { Accept: 'application/json' }, signal: ctrl ? ctrl.signal : undefined
    }).then(function (res) {
      status = res.status;
      return res.text().then(function (text) {
        var body = null;
        try { body = JSON.parse(text); } catch (e) { body = null; }
        if (!res.ok) {
          var msg = body && body.error ? body.error : (text || res.statusText || '').slice(0, 160);
          if (status === 401) msg += keyParam ? ' (the key in this page\'s URL was refused)' : ' (open this page as /?key=YOUR_API_KEY)';
          state.error = { kind: 'http', status: status, code: body && body.code, message: (body && body.code ? body.code + ': ' : '') + msg };
        } else if (!body || typeof body !== 'object' || Array.isArray(body)) {
          state.error = { kind: 'bad', status: status, message: 'the reply is not a JSON object' };
        } else {
          state.data = body;
          state.receivedPerf = performance.now();
          state.lastOkPerf = state.receivedPerf;
          state.error = null;
        }
      });
    }).catch(function (e) {
      state.error = e && e.name === 'AbortError'
        ? { kind: 'timeout', message: 'api/dashboard took over ' + TIMEOUT_MS / 1000 + ' s' }
        : { kind: 'network', message: 'server unreachable' };
    }).then(function () {
      clearTimeout(to);
      state.inFlight = false;
      render();
      if (state.again) { state.again = false; poll(); return; }
      var wait = (state.error ? RETRY_MS : POLL_MS) - (performance.now() - started);
      state.timer = setTimeout(poll, Math.max(50, wait));
    });
  }

  function render() {
    // each part on its own: one bad field must not blank the rest or stop the polling loop
    [renderStatus, renderCharts, renderSessions].forEach(function (f) {
      try { f(); } catch (e) {
        if (window.console) console.error('dashboard ' + f.name + ' failed: ' + (e && e.stack || e));
      }
    });
  }

  // while stale, keep the clock moving so the data visibly slides away
  setInterval(function () {
    if (state.data && stale()) { renderStatus(); renderCharts(); }
  }, 1000);

  renderTabs();
  renderWindowSeg();
  poll();
})();
