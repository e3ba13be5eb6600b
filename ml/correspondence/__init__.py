"""Dense correspondence as a training signal, from demonstrations alone: pixel matches between two RGB-D views from
depth and camera poses (`matches`), training pairs with their matches and non-matches (`pairs`), object masks by 3D
background subtraction (`masks`), the descriptor-map cells that see the robot (`robot_cells`), rotation, scale and
shear augmentation of images with their matches (`augment`) and the pixelwise contrastive loss (`loss`).
"""
