"""What a reader sees: figures, sliders, notebooks executed, the report, its site and the course.

* :mod:`~safecbf.pages.plots` and :mod:`~safecbf.pages.widgets` — figures and sliders;
* :mod:`~safecbf.pages.execute` — a notebook run as Jupyter runs it;
* :mod:`~safecbf.pages.course` — graded assignments from the teacher's notebooks;
* :mod:`~safecbf.pages.site` — the course page and links between pages;
* :mod:`~safecbf.pages.report` — the HTML reproduction report.
"""
