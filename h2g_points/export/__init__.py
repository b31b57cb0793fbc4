"""h2g_points.export"""
