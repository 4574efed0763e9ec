"""mkdocs hooks of this site (``hooks:`` in mkdocs.yml).

The docstrings use Sphinx's roles (``:func:`name```), which the Google-style
renderer of mkdocstrings shows verbatim; the reference pages show the name
alone, as code.
"""

import re

_ROLE = re.compile(r":(?:func|class|meth|mod|data|attr|obj|exc):(?=<code>)")


def on_page_content(html, **kwargs):
    return _ROLE.sub("", html)
