"""Image quality (PSNR, SSIM, LPIPS) and the scoring of a split."""
