"""Scene-graph construction algorithms (CURB-OSG): labels, roads and intersections, static object
fusion, dynamic tracks and evaluation. Pure numpy/scipy/networkx; no store, SQL or gRPC.

Results are frozen records that the graph builder turns into the store's write verbs.
"""
