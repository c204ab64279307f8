(function () {
  var get = function (id) { return document.getElementById(id); };
  var f = { set: get('f-set'), ok: get('f-ok'), failed: get('f-failed') };
  if (!f.set) { return; }
  function matches(el) {
    return (f.set.value === 'all' || el.dataset.set === f.set.value) &&
      (f.ok.value === 'all' || el.dataset.ok === f.ok.value) &&
      (f.failed.value === 'all' || el.dataset.failed === f.failed.value);
  }
  function apply() {
    var shown = 0;
    document.querySelectorAll('[data-ok]').forEach(function (el) {
      var m = matches(el);
      el.hidden = !m;
      if (m && el.tagName === 'SECTION') { shown += 1; }
    });
    get('f-count').textContent = shown + ' shown';
  }
  [f.set, f.ok, f.failed].forEach(function (s) { s.addEventListener('change', apply); });
  document.querySelectorAll('section.episode').forEach(function (sec) {
    var cursor = sec.querySelector('svg.map .cursor');
    if (!cursor) { return; }
    sec.querySelectorAll('.step[data-x]').forEach(function (st) {
      st.addEventListener('mouseenter', function () {
        cursor.setAttribute('cx', st.dataset.x);
        cursor.setAttribute('cy', st.dataset.y);
      });
    });
  });
  apply();
})();
