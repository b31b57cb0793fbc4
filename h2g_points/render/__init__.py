"""h2g_points.render"""
