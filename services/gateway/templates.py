"""The web pages (Jinja2, autoescaped): instructions and consent, one question per page with its
own instructions and the target in view (section 7.4), the chat view, the exit survey with the
guess's result, the completion code and the admin page; and the one script (served from the
gateway itself, as the Content-Security-Policy allows) that shows "thinking" at once."""
from __future__ import annotations

from jinja2 import DictLoader, Environment, select_autoescape

BASE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>opal{% if title %} · {{ title }}{% endif %}</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<script src="/opal.js" defer></script>
<style>
 body { font-family: system-ui, sans-serif; max-width: 60rem; margin: 2rem auto; padding: 0 1rem; color: #222; }
 .instructions { background: #f3f6fa; border-left: 4px solid #3b6ea5; padding: .6rem 1rem; margin: 1rem 0;
                 font-size: 1.1rem; }
 .progress { color: #555; margin: 0; }
 .layout { display: flex; gap: 2rem; align-items: flex-start; } .main { flex: 1; }
 .yours { position: sticky; top: 1rem; text-align: center; background: #fff7f7; border: 2px solid #d33;
         padding: .5rem; border-radius: 6px; }
 .yours p { margin: 0 0 .3rem; font-weight: bold; } .yours img { width: 160px; height: 160px; }
 .grid { display: flex; flex-wrap: wrap; gap: .5rem; }
 .grid img, .grid button img { width: 96px; height: 96px; image-rendering: pixelated; border: 2px solid #ddd; }
 .grid .target img { border-color: #d33; box-shadow: 0 0 0 3px #d33; }  /* a ring that keeps the size */
 .few img { width: 160px; height: 160px; }
 .big img { width: 224px; height: 224px; image-rendering: pixelated; }
 figure { margin: 0; text-align: center; } figcaption { font-size: .9rem; color: #555; }
 button { font-size: 1rem; padding: .5rem 1.2rem; margin: .2rem; cursor: pointer; border: 1px solid #3b6ea5;
          border-radius: 4px; background: #eaf1f9; }
 button:hover { background: #d3e2f3; }
 .pick .grid button { padding: 0; border: none; background: none; }
 .pick .grid button:hover img { border-color: #3b6ea5; }
 .answers { margin-top: 1rem; }
 .thinking { font-weight: bold; color: #3b6ea5; }
 body.busy form { opacity: .5; pointer-events: none; }
 .result { font-size: 1.2rem; font-weight: bold; } .result.right { color: #161; } .result.wrong { color: #a11; }
 .kept { background: #fff8e1; border-left: 4px solid #c90; padding: .5rem 1rem; }
 .chat p { margin: .2rem 0; } .chat .you { color: #3b6ea5; } .error { color: #b00; }
 table { border-collapse: collapse; } td, th { border: 1px solid #ccc; padding: .2rem .5rem; }
</style></head><body>
<h1>opal</h1>
{% if error %}<p class="error" role="alert">{{ error }}</p>{% endif %}
{% block body %}{% endblock %}
</body></html>"""

# The person's answer can take the services seconds (the first one most): say so at once, and
# send a page's form only once.
SCRIPT = """document.addEventListener("submit", function (event) {
  if (document.body.classList.contains("busy")) { event.preventDefault(); return; }
  document.body.classList.add("busy");
  var note = document.getElementById("thinking");
  if (note) { note.hidden = false; }
});
"""

CONSENT = """<div class="instructions" id="question">Before you start</div>
<p>This is a research study of a system that learns what words mean from the people it talks to.</p>
<ul>
 <li>You will see an image. <b>Describe it with one property</b> (for example "red" or "striped"), so that the
     system can find it among many others.</li>
 <li>The system then asks you questions, one per page: whether a property applies to your image or to
     another image, or to click the images that have a property. If a picture cannot show the property
     (for example "soft" or "heavy"), answer <b>Can't tell</b>.</li>
 <li>Your image stays in view on every page. At the end the system guesses your image, and a short survey
     gives you a completion code. It takes about five minutes.</li>
 <li>Your answers and survey are recorded and used to train the system; no name, address or account is
     recorded. You can stop at any time by closing this page.</li>
</ul>
<form method="post" action="/answer"><input type="hidden" name="csrf" value="{{ csrf }}">
 <button type="submit" name="answer" value="agree">I agree, start</button></form>"""

PAGE = """{% extends "base" %}{% block body %}
{% if page.kind == "consent" %}""" + CONSENT + """{% else %}
{% if page.progress %}<p class="progress" id="progress">{{ page.progress }}</p>{% endif %}
<div class="layout"><div class="main">
<div class="instructions" id="question">{{ page.text }}</div>
{% if page.note %}<p>{{ page.note }}</p>{% endif %}
{% if unreported and page.kind in ("survey", "done") %}<p class="kept" id="kept" role="status">
 Your answer is kept. The system is slow to store it right now, and sends it again by itself: nothing is lost.
 {% if page.kind == "survey" %}You can fill in the survey meanwhile.{% endif %}</p>{% endif %}
{% if page.kind == "pick" %}
 <form method="post" action="/answer" class="pick"><input type="hidden" name="csrf" value="{{ csrf }}">
 <p><button type="submit" name="answer" value="none" class="none">None of these</button></p>
 <div class="grid">{% for image in page.images %}
  <button type="submit" name="answer" value="{{ image }}" aria-label="image {{ image }}"><img src="/image/{{ image }}" alt="image {{ image }}"></button>
 {% endfor %}</div></form>
{% elif page.kind == "survey" and page.result %}
 {% if page.result == "right" %}<p class="result right" id="result">The system found your {{ noun }}.</p>
 {% else %}<p class="result wrong" id="result">The system's guess was not your {{ noun }}.</p>
 <div class="grid few">
  <figure class="target"><img src="/image/{{ page.images[0] }}" alt="your {{ noun }}">
   <figcaption>your {{ noun }}</figcaption></figure>
  <figure><img src="/image/{{ page.images[1] }}" alt="the system's guess"><figcaption>its guess</figcaption></figure>
 </div>
 {% endif %}
{% else %}
 <div class="grid{% if page.images|length == 1 %} big{% elif page.images|length <= 4 %} few{% endif %}">
 {% for image in page.images %}
  <span class="{% if page.kind == 'describe' and page.target == image %}target{% endif %}"><img src="/image/{{ image }}" alt="image {{ image }}"></span>
 {% endfor %}</div>
 {% if page.kind == "describe" and page.target is defined %}<p>Yours is the one outlined in red.</p>{% endif %}
{% endif %}
 {% if page.kind in ("describe", "reply") %}
 <form method="post" action="/answer" class="answers"><input type="hidden" name="csrf" value="{{ csrf }}">
  <input name="text" maxlength="{{ max_text }}" size="50" autofocus aria-label="your answer" required>
  <button type="submit">Send</button></form>
 {% elif page.kind in ("yes-no", "guess", "confirm-action") %}
 <form method="post" action="/answer" class="answers"><input type="hidden" name="csrf" value="{{ csrf }}">
  <button type="submit" name="answer" value="yes">Yes</button><button type="submit" name="answer" value="no">No</button>
  {% if page.can_tell %}<button type="submit" name="answer" value="can't tell">Can't tell</button>{% endif %}</form>
 {% elif page.kind in ("waiting", "failed") %}
 <form method="post" action="/retry"><input type="hidden" name="csrf" value="{{ csrf }}">
  <button type="submit">Try again</button></form>
 {% elif page.kind == "survey" %}
 <form method="post" action="/survey"><input type="hidden" name="csrf" value="{{ csrf }}">
 {% for key, question in survey %}<fieldset><legend>{{ question }}</legend>
  {% for label in likert %}<label><input type="radio" name="{{ key }}" value="{{ loop.index0 }}" required> {{ label }}</label> {% endfor %}
 </fieldset>{% endfor %}
 <p><label>Anything else? <input name="comment" maxlength="{{ max_text }}" size="50"></label></p>
 <button type="submit">Finish</button></form>
 {% elif page.kind == "done" %}
 <p>Your completion code: <strong id="code">{{ page.code }}</strong>
 (enter it where you took this task, to show that you finished it).</p>
 <form method="post" action="/new"><input type="hidden" name="csrf" value="{{ csrf }}"><button type="submit">Another dialog</button></form>
 {% endif %}
 <p id="thinking" class="thinking" role="status" hidden>Thinking&hellip; the system is working on your answer.</p>
</div>
{% if page.target is defined and page.target >= 0 and page.kind not in ("describe", "survey") %}
<aside class="yours"><p>Your {{ noun }}</p><img src="/image/{{ page.target }}" alt="your {{ noun }}"></aside>
{% endif %}
</div>
{% endif %}
{% if chat %}<div class="chat">{% for speaker, text in transcript %}<p class="{{ speaker }}"><b>{{ speaker }}:</b> {{ text }}</p>{% endfor %}</div>{% endif %}
{% endblock %}"""

NOT_READY = """{% extends "base" %}{% block body %}
<p class="instructions">{{ message }}</p><p><a href="/">{{ link or "Reload" }}</a></p>{% endblock %}"""

ADMIN = """{% extends "base" %}{% block body %}
<h2>Dialogs</h2>
<p>{{ live }} live, {{ finished }} finished, {{ abandoned }} abandoned, success rate {{ success }}.</p>
<table><tr><th>session</th><th>turns</th><th>state</th></tr>
{% for row in sessions %}<tr><td>{{ row.session }}</td><td>{{ row.turns }}</td><td>{{ row.status }}</td></tr>{% endfor %}</table>
<h2>Labels acquired, by predicate</h2>
<table><tr><th>predicate</th><th>labels</th></tr>
{% for predicate, count in labels %}<tr><td>{{ predicate }}</td><td>{{ count }}</td></tr>{% endfor %}</table>
<h2>Model versions</h2>
<table><tr><th>model</th><th>version</th></tr>
{% for name, version in models %}<tr><td>{{ name }}</td><td>{{ version }}</td></tr>{% endfor %}</table>
<p><img src="/admin/plot.png" alt="success and labels over time"></p>
{% endblock %}"""

environment = Environment(loader=DictLoader({"base": BASE, "page": PAGE, "not-ready": NOT_READY, "admin": ADMIN}),
                          autoescape=select_autoescape(default=True, default_for_string=True))


def render(name: str, **context) -> str:
    return environment.get_template(name).render(**context)
