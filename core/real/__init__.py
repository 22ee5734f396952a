"""Importers of real driving data: Argoverse 2, L5Kit (Lyft / Woven), ScenarioNet.

Each reads its source in place and returns a validated `Scene` at 10 Hz:
`core.load_scene("av2:DIR")`, `"l5kit:PATH.zarr[#SCENE]"`, `"scenarionet:FILE.pkl"`.
"""
