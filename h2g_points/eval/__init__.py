"""h2g_points.eval"""
