"""Planning: the OSM walking graph, route, subgoals and carrot (global); constant-curvature arcs scored on a cost map
and the 1-D speed profile (local); the navigator that ties them together."""
