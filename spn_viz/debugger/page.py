"""Scripts the page runs: the keyboard shortcuts and the link that carries the view."""

from __future__ import annotations

KEYS_JS = """<img src="data:," style="display:none" onerror="
if (!window.__spnKeys) { window.__spnKeys = true;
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
# plan): once the field exists, a URL query is typed into it (the server restores that
# view); after that the URL follows the field, which the server keeps current.
LINK_JS = """<img src="data:," style="display:none" onerror="
if (!window.__spnLink) { window.__spnLink = true;
  const want = location.search.slice(1);
  const scene = (q) => new URLSearchParams(q).get('scene');
  let tries = 0, typedAt = 0, shown = null;
  const field = () => { const l = [...document.querySelectorAll('label')]
      .find(l => l.textContent.trim() === 'Link');
    return l ? l.closest('div').parentElement.querySelector('input') : null; };
  setInterval(() => {
    const el = field();
    if (!el || !el.value) return;
    const pending = want && tries < 4 && scene(el.value) !== scene(want);
    if (pending) {
      if (Date.now() - typedAt > 2500) { tries += 1; typedAt = Date.now();
        Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, 'value').set.call(el, want);
        el.dispatchEvent(new Event('input', {bubbles: true})); }
      return; }
    if (el.value !== shown && document.activeElement !== el) {
      shown = el.value; history.replaceState(null, '', '?' + el.value); }
  }, 300);
}">"""
