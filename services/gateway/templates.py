"""The web pages (Jinja2, autoescaped): one question per page with its own instructions (section
7.4), the chat view, the exit survey, the completion code and the admin page."""
from __future__ import annotations

from jinja2 import DictLoader, Environment, select_autoescape

BASE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>opal{% if title %} · {{ title }}{% endif %}</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 body { font-family: system-ui, sans-serif; max-width: 60rem; margin: 2rem auto; padding: 0 1rem; color: #222; }
 .instructions { background: #f3f6fa; border-left: 4px solid #3b6ea5; padding: .6rem 1rem; margin: 1rem 0; }
 .grid { display: flex; flex-wrap: wrap; gap: .5rem; }
 .grid img, .grid button img { width: 96px; height: 96px; image-rendering: pixelated; border: 2px solid #ddd; }
 .grid .target img { border-color: #d33; }
 .big img { width: 224px; height: 224px; image-rendering: pixelated; }
 button { font-size: 1rem; padding: .4rem 1rem; margin: .2rem; cursor: pointer; }
 .pick button { padding: 0; border: none; background: none; }
 .chat p { margin: .2rem 0; } .chat .you { color: #3b6ea5; } .error { color: #b00; }
 table { border-collapse: collapse; } td, th { border: 1px solid #ccc; padding: .2rem .5rem; }
</style></head><body>
<h1>opal</h1>
{% if error %}<p class="error" role="alert">{{ error }}</p>{% endif %}
{% block body %}{% endblock %}
</body></html>"""

PAGE = """{% extends "base" %}{% block body %}
<div class="instructions" id="question">{{ page.text }}</div>
{% if page.note %}<p>{{ page.note }}</p>{% endif %}
{% if page.kind == "pick" %}
 <form method="post" action="/answer" class="pick"><input type="hidden" name="csrf" value="{{ csrf }}">
 <div class="grid">{% for image in page.images %}
  <button type="submit" name="answer" value="{{ image }}" aria-label="image {{ image }}"><img src="/image/{{ image }}" alt="image {{ image }}"></button>
 {% endfor %}</div>
 <button type="submit" name="answer" value="none">none of these</button></form>
{% else %}
 <div class="grid{% if page.images|length == 1 %} big{% endif %}">{% for image in page.images %}
  <span class="{% if page.target == image %}target{% endif %}"><img src="/image/{{ image }}" alt="image {{ image }}"></span>
 {% endfor %}</div>
 {% if page.kind in ("describe", "reply") %}
 <form method="post" action="/answer"><input type="hidden" name="csrf" value="{{ csrf }}">
  <input name="text" maxlength="{{ max_text }}" size="60" autofocus aria-label="your answer" required>
  <button type="submit">Send</button></form>
 {% elif page.kind in ("yes-no", "guess", "confirm-action") %}
 <form method="post" action="/answer"><input type="hidden" name="csrf" value="{{ csrf }}">
  <button type="submit" name="answer" value="yes">Yes</button><button type="submit" name="answer" value="no">No</button></form>
 {% elif page.kind == "waiting" %}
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
 <p>Your completion code: <strong id="code">{{ page.code }}</strong></p>
 <form method="post" action="/new"><input type="hidden" name="csrf" value="{{ csrf }}"><button type="submit">Another dialog</button></form>
 {% endif %}
{% endif %}
{% if chat %}<div class="chat">{% for speaker, text in transcript %}<p class="{{ speaker }}"><b>{{ speaker }}:</b> {{ text }}</p>{% endfor %}</div>{% endif %}
{% endblock %}"""

NOT_READY = """{% extends "base" %}{% block body %}
<p class="instructions">{{ message }}</p><p><a href="/">Reload</a></p>{% endblock %}"""

ADMIN = """{% extends "base" %}{% block body %}
<h2>Dialogs</h2>
<p>{{ live }} live, {{ finished }} finished, success rate {{ success }}.</p>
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
