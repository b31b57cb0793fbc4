"""h2g_points.scene"""
