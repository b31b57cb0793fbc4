"""h2g_points.supervision"""
