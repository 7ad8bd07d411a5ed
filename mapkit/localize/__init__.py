"""Localization from one scan in a known map: the :class:`~mapkit.localize.interface.Localizer`
interface and its :class:`~mapkit.localize.interface.Hypotheses`, and the stages every
localizer shares."""
