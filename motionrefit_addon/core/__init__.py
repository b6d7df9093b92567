"""The bpy-free motion core (numpy only).

Data flow: Action -> :class:`Clip` -> keypoints (:mod:`fk`) -> windows (:mod:`windows`,
:mod:`canonical`, :mod:`normalize`) -> sampler -> keypoints -> fit (:mod:`fit`) -> Clip.
Axes and units are defined once in :mod:`axes`; the skeleton in :mod:`skeleton`.
"""
