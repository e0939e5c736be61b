"""The embedded world: a procedural city on the real OSM extract, its camera and LiDAR renderer, moving agents, the
expert under the hidden operator cost, and the sequences it writes in the CODa layout. One data source among others:
the stages never import it."""
