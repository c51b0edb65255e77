# GS-ViewBridge, VIGOR same-area, unknown orientation (paper Table 1, same-area columns).
# Same training settings as the cross-area experiment; all four cities, same-area lists.
base: vigor_cross_unknown_gs_viewbridge.yaml
run:
  name: vigor_same_unknown_gs_viewbridge
data:
  area: same
  cities: []  # every city under data.root (NewYork, Seattle, SanFrancisco, Chicago)
