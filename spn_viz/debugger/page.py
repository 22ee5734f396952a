"""Scripts the page runs: the keyboard shortcuts and the link that carries the view."""

from __future__ import annotations

# KEYS_JS also narrows the tabs' side padding (viser's dock tabs: 0.9 em a side) so all seven
# tabs (Triage, Plans, Why, Inspect, Agents, Events, Plots) sit on one row of the panel.
KEYS_JS = """<img src="data:," style="display:none" onerror="
if (!window.__spnKeys) { window.__spnKeys = true;
  const st = document.createElement('style');
  st.textContent = '[role=tab][data-dock-tab] { padding: 0 0.5em !important; }';
  document.head.appendChild(st);
  const click = (t) => { const b = [...document.querySelectorAll('button')]
      .find(b => b.textContent.trim() === t); if (b) b.click(); };
  document.addEventListener('keydown', (e) => {
    const el = document.activeElement;
    if (el && (el.tagName === 'INPUT' || el.tagName === 'TEXTAREA' || el.isContentEditable))
      return;
    // a focused slider keeps its own arrows and Home/End; space still plays and pauses
    if (el && el.getAttribute('role') === 'slider' && e.key !== ' ') return;
    const map = {' ': 'play/pause', 'ArrowLeft': '-1', 'ArrowRight': '+1', 'Home': 'start',
                 'End': 'end'};
    if (map[e.key]) { e.preventDefault(); click(map[e.key]); }
  });
}">"""
# The page's URL and the Link field carry the view (scene, mode, policy, frame, agent,
# plan, tab): once the field exists, a URL query is typed into it (the server restores that
# view) and its tab is clicked; after that the page tells the server, through the field,
# the tab the user opens (`tab=NAME`: the server redraws what the tab shows) and the frame
# of a click on a plot over frames (layout meta `spn-seek`; `frame=N`: the server seeks
# there). A notice names no view, so one sent as the view changes cannot bring the old view
# back. The server answers each with the whole link, and the URL follows the field. The
# query is retyped (every 2.5 s, 4 tries: what is typed before the browser's input reaches
# the server is lost) until the server says it has read it (`LINK_READ_ID`'s `data-q`, set
# by `link_read_html`) or shows its view: a link naming part of a view (`scene=...&frame=N`)
# never equals the whole link shown, and each retype would open it again, undoing what the
# user did since.
LINK_JS = """<img src="data:," style="display:none" onerror="
if (!window.__spnLink) { window.__spnLink = true;
  const want = location.search.slice(1);
  const view = (q) => { const p = new URLSearchParams(q); p.delete('tab'); p.sort();
    return p.toString(); };
  const tabOf = (q) => new URLSearchParams(q).get('tab');
  let tries = 0, typedAt = 0, shown = null, restored = false, tabTries = 0;
  let tabDone = !tabOf(want);
  const field = () => { const l = [...document.querySelectorAll('label')]
      .find(l => l.textContent.trim() === 'Link');
    return l ? l.closest('div').parentElement.querySelector('input') : null; };
  const type = (el, v) => {
    Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, 'value').set.call(el, v);
    el.dispatchEvent(new Event('input', {bubbles: true})); };
  const tabs = () => [...document.querySelectorAll('[role=tab]')];
  const active = () => { const t = tabs().find(t => t.getAttribute('aria-selected') === 'true');
    return t ? t.textContent.trim() : null; };
  setInterval(() => {
    for (const p of document.querySelectorAll('.js-plotly-plot')) {
      if (p.__spnSeek || !p.on || !p.layout || p.layout.meta !== 'spn-seek') continue;
      p.__spnSeek = true;
      p.on('plotly_click', (ev) => { const f = field(); const pt = ev && ev.points && ev.points[0];
        if (!f || !f.value || !pt) return;
        type(f, 'frame=' + String(Math.round(pt.x))); });
    }
    const el = field();
    if (!el || !el.value) return;
    const read = document.getElementById('spn-link-read');
    if (view(el.value) === view(want) || (read && read.dataset.q === want))
      restored = true;  // once: then the view is the user's
    if (want && !restored && tries < 4) {
      if (Date.now() - typedAt > 2500) { tries += 1; typedAt = Date.now(); type(el, want); }
      return; }
    if (!tabDone) {  // the link's tab, clicked until it is the one open
      const t = tabs().find(t => t.textContent.trim() === tabOf(want));
      if (!t || active() === tabOf(want) || tabTries >= 10) tabDone = true;
      else { tabTries += 1;  // viser's dock tabs open on a pointer drag or a key, not click()
        t.dispatchEvent(new KeyboardEvent('keydown', {key: 'Enter', bubbles: true})); return; } }
    // a notice typed is answered with the whole link: until then nothing more is typed
    const whole = new URLSearchParams(el.value).has('scene');
    const tab = active();
    if (tab && whole && tabOf(el.value) !== tab && document.activeElement !== el) {
      type(el, 'tab=' + encodeURIComponent(tab)); return; }
    if (el.value !== shown && whole && document.activeElement !== el) {
      shown = el.value; history.replaceState(null, '', '?' + el.value); }
  }, 300);
}">"""

LINK_READ_ID = "spn-link-read"


def link_read_html(query: str) -> str:
    """The hidden element telling the page which query typed in the Link field the server
    has read (`LINK_JS` stops retyping its URL's query once it is this one)."""
    import html

    q = html.escape(query, quote=True)
    return f'<span id="{LINK_READ_ID}" data-q="{q}" style="display:none"></span>'
