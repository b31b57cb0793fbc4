"""h2g_points.geometry"""
