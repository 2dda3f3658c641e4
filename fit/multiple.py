"""The fit beyond single scattering: the glow corrected by Monte Carlo, iterated.

At the concentrations that give a bright glow, light scattered more than once adds
10–200 % to the single-scattered glow (issue 7; Narasimhan et al. 2006 dilute until it
does not, which weakens the glow until noise and stray light win). The correction keeps
the fast, differentiable single-scattering model and multiplies its glow by what a
renderer with all orders of scattering finds at the current estimate θ₀:

    measurement ≈ T · reference + σs L Ĝ(σt, g) · (1 + r₀(x) · growth(θ)),
    r₀(x) = smooth(M / S)(x) at θ₀,

M the glow that orders above one add (Monte Carlo: all orders minus the single-
scattering tally of the same paths), S the model's own single-scattered glow, and
growth = exp(a_k log(σs/σs₀) − a_L (σt − σt₀) + a_g (g − g₀)) (``fit.problem.ms_factor``).

- The ratio M/S is what is smoothed (``render_correction``, ``_smoothed``: a window that
  grows with the distance from the bulb), on an image of at most ``size`` pixels across,
  interpolated to the photo's pixels — after its radial profile (ring means about the
  bulb's image, ``_radial_profile``) is divided out: M/S grows steeply and convexly
  outward, and a window smoothing it directly raised it by ½σ²∇²r, 6-12 % 5-16 pixels
  out on regular milk at the truth, enough to move the fixed point of the iteration by
  12-19 % in σs and σt; with the profile out, the correction at the truth agrees with the
  photograph's own excess within its noise, ring by ring. It is not bounded: far from the
  bulb the excess rides on rare paths of large contribution, and a bound of 100× the single glow per pixel and
  batch had dropped 30–65 % of it 16–40 pixels from the bulb on lowfat milk.
- A photo wider than ``size`` gets a coarser correction image (``_Grids``): its pixels
  hold area means of M and S (S's exact, from the photo's own), the ratio's radial profile
  is evaluated at the photo's pixels' distances (extrapolated to the bulb's centre), and
  outside the tank's image the rest is held at its nearest value inside. Before (the coarse ratio interpolated bilinearly from the coarse pixels'
  centres, zeros outside the tank), fits of 64-pixel photos from the truth's own
  correction at 32 pixels (2048 paths, the cost of 64 pixels at 512) came out σs −6…−13 %
  on espresso and −11…−19 % on regular milk (σt +5…+7 %), at 16 pixels (8192 paths)
  −8…−17 % and −20…−31 % (σt +14…+21 %); now −2.6…+4.1 % and −3.7…+4.4 % (σt within
  1.1 %) at 32, −9.2…+7.1 % and −8.7…−1.4 % (σt −3.8…+1.3 %) at 16 (3 seeds each; at
  64 pixels, the photo's own, −4.5…+5.6 % and −6.1…+4.9 %, unchanged). The correction's
  noise per pixel matters more there: a 256-pixel espresso photo from the truth's own
  128-pixel correction came out σs −5…−9 % at 256 paths per pixel (`dilumen fit`'s
  default), −1.3…+1.6 % but G −3.7 % at 1024, and −5.1…+0.1 % on a 64-pixel correction at
  1024 (the cost of 128 at 256); the first-order pull of that noise on least squares
  (Σ w Var(model) grows with σs) accounts for 1.1–2.2 points of the 5–9.
- By default the excess is scaled with σs to first order (a_k = 1, a_L = a_g = 0: double
  scattering, the bulk of it, grows as σs² against single scattering's σs): the fit then
  knows that more σs brings more multiple scattering. (A factor frozen at θ₀ leaves that
  to the iteration, which then oscillates about the answer with a ratio near −MS/(1 + MS).)
- With ``MsSettings.derivatives`` the slopes come from the renderer's derivative tallies
  (score functions of the path contributions, which go as Π σs p(μ_i; g) · e^{−σt L}):
  a_k = ⟨k⟩_M − 1, a_L = ⟨L⟩_M − ⟨L⟩_S, a_g = ⟨G⟩_M − ⟨G⟩_S — a first-order differentiable
  Monte Carlo estimate of the excess, re-centred at every correction. It is not the
  default because it measured worse: from the truth's own correction (two seeds, 512 paths
  per pixel, 64×64), σs and σt came out 1–42 % off on lowfat milk and up to 7.6 % on
  shampoo with the tallies' slopes (image means or per pixel) against 0.1–15 % and ≤ 5 %
  with the σs scaling; the slopes, though unbiased (tests/test_montecarlo.py), let the
  fit trade the map's Monte Carlo noise for σs, σt and g (g moved up to 0.09 on milk).
- κ, the glow's own extinction (fit.problem), is held at 0 in the corrected fit
  (``MsSettings.kappa_std`` 10⁻⁶; stop 35, free before): the single-scattering fit frees κ
  because multiple scattering reshapes the glow's fall-off, and once the correction models
  that there is no physics left for κ: the single glow's extinction is σt. Free, κ took up the
  Monte Carlo noise of the photograph's and the map's far rings, where multiple scattering is
  as bright as the single glow (M/S 0.9–1.2 at 20–34 pixels from the bulb at 22–26 %), and σs
  followed it: 1–2 % per 0.04 of κ. Measured on six Monte Carlo photographs each of
  shampoo and espresso (benchmarks/bench_kappa.py: 64×64, 8192 paths per pixel, the whole
  iteration at 2048 paths per correction, the same correction seeds both ways): with κ free,
  κ came out +0.02 and +0.05 on average and σs's mean error per channel +0.7…+2.3 % (standard
  errors 0.3–0.8 %), its rms 2.0–2.2 % against a reported std of 1.4–2.0 %, 30 of 36 channels
  with σs and σt within 3 %; with κ = 0, σs's mean error −0.0…+0.5 % (± 0.1–0.3 %), its rms
  0.6–0.7 % against a std of 0.9 %, 36 of 36 within 3 %. The price: σt's mean error +0.5…+1.4 %
  with κ = 0 (−0.8…+0.4 % free), its rms 1.2–1.4 % against a std of 0.9–1.1 %, and the 90 %
  coverage of σt 28 of 36 (31 free) and of g 30 of 36 (31 free). On bench_multiple's apple
  juice (1–2 %), G's σt, −3.1 % ± 1.5 % with κ free, is +0.9 % ± 0.8 % with κ = 0 (R +1.7 %
  ± 0.9 %, B +0.0 % ± 0.3 %): the glow's fall-off, no longer absorbed by κ, measures σt
  beside the bulb's four partly covered pixels, and σt's std falls 2–3×. The model's single
  glow agrees with the Monte Carlo's single-scattering tally within 0.3 % in every ring (espresso at the truth,
  4096 paths), and the merged photographs with the rendered radiance within 0.02 %: the bias
  was the fit's freedom, not a renderer's or the camera's. (At 512 paths per correction,
  before the ring profile's variance and pooling, κ = 0 had put σt −9.1…+4.8 % off on maps
  at the truth, against 1.0 % with κ free; an early version, before the ring profile and the
  noise weights, had found σs 21–39 % off on apple juice with κ free.)
- Where multiple scattering dominates the iteration is neutral in σs: on regular milk
  (200–300 %) the fit from a map rendered at 0.9 σs (σt kept) returns σs 6–16 % low, with
  κ free or fixed — the fit follows the map rather than the photograph, and from there
  the iterates wander by the map's noise (σs of the G channel 0 → −9…−19 % over 8–10
  corrections from the truth's neighbourhood). The slope a_k = ⟨k⟩_M − 1 of the excess is
  not 1 there but 1.4 by the bulb to 4 far from it (the derivative tallies in rings,
  ``MsSettings.slopes``: within 2 % of renders at σs and 0.9 σs); given those slopes, the fit
  from the truth's own map lands 11–27 % low in σs (lower χ² to first order, not at the
  truth): not a remedy yet, hence ``derivatives`` off. That is not the map's noise nor its
  smoothing: the Gauss–Newton step from the truth with those slopes is −15…−23 % in σs
  (g −0.04…−0.08, κ −0.2…−0.3; 7 std of its own) with maps of 512, 2048 and 4096 paths
  per pixel and windows of 0.5–3 pixels, against −0.3…−3.5 % with the σs scaling (std
  0.8–0.9 %), while ring by ring the photo agrees with S + M at the truth within 0.97–1.03
  (2 std) inside 32 pixels; and 20 % away the exponential growth undershoots the ratio
  rendered there by 5–10 %, so a search on the self-consistent χ² (renders at every
  step, the same seeds) found it flat to ±20–60 for 5 % moves along that valley, with a
  floor of +7…+86 from the map's discreteness for moves under 1 %: no remedy either.

The start: the single-scattering fit, except when a quick look (16 paths per pixel)
finds multiple scattering above ``similarity_above`` (50 %) of the glow in a channel: there
that fit misplaces σs and g, and the iteration from it reached a second fixed point
(lowfat milk B, σt −88 %); those start from σt and σs(1 − g) of the single fit with a high
albedo (``similarity_start``). A channel whose single-scattering fit absorbs negatively
(σa below 0 by 3 std and a tenth of σs, ``unphysical_channels``: lowfat milk R, σa −2.1 σt,
g −0.88) starts from its own bulb's σt (``fit.lsq.bulb_attenuation``; where the bulb covers
no pixel wholly, as at 64×64, the neighbour's σt too where multiple scattering dominates, and
the initial guess's elsewhere) with the albedo and g of the nearest channel
that does not (``borrowed_start``): from its own minimum it had stayed lost (σs −50 %, σt −37 %,
g −1.85 off); from the neighbour's, σs −2.8 %, σt −2.1 %, g −0.007. (With the initial guess's
σt, which without core pixels is 1.02 σs of its g scan, a second photograph of lowfat milk,
seed 26, started R 150 % high and had not settled after five corrections; from G's σt, +10 %,
it converged at the fifth, σs −2.7 / +0.2 / −0.5 %.)

The iteration: fit; render the correction at the estimate; refit; until σs, σt and g
move by less than ``tol`` of their standard deviations (the data's and the correction's
Monte Carlo noise together), at most ``max_iterations`` corrections. Every correction
has seeds of its own, and the batches of all corrections rendered within ``pool_within``
std of the latest estimate are pooled into its map, so that the map's noise falls as the iteration settles
(the same seeds every time — common random numbers — left the estimate wandering by
0.5–1.4 std: the tracer's discrete choices make the map a discontinuous function of the
estimate). A move then holds the noise by which the new pool's map differs from the old
one's (``_move_noise_factor``: exact for pools of batches of equal paths, nested or not).
Once a move lies within that noise for every parameter, family-wise at 5 % (``move_threshold``:
2.77 times it for nine parameters), the fixed point is reached
to the noise the reported std carries: the iteration has converged (``converged_at``).
That is the issue's test of a tenth of a std made possible under Monte Carlo noise: the
move between two maps of fresh paths holds their noise, and where the correction's noise
is most of the std (espresso, shampoo: 0.5-0.8 of it) that move cannot fall below a tenth
of a std in five corrections. Converged, the iteration goes on only to average the map's
noise down, and stops once that noise is below ``MC_STOP_SHARE`` of the std of σs and σt
(``stopped_by``: "moves_within_monte_carlo_noise"; where multiple scattering dominates,
not before the pool holds ``dominant_pool_of`` batches, which one correction completes once
the iteration has converged on at least a sixth of them, ``licenses_completion``), or at
``max_iterations``. (Lowfat milk at
16 ml, stop 30: on Mitsuba's photograph it converged at the third correction, and stopped
there, at 165 s, R's σs came out −3.7 % ± 1.5 %, against −1.7 % after five; on our
renderer's it did not converge in five, its moves at the fourth 1.7–3.0 times their noise
and all one way, a drift that ``fixed_point_gain``, 0 by construction where the model's
slopes are the tallies', does not see. Tried against that drift, and worse: Anderson mixing
of depth 2 diverged, R σs −10.6 %; pooling within 2 std, R jumped to −10.4 %; carrying
maps of 32 pixels left σs −5…−10 %.)

Where the setup is mirror-symmetric (``model.scene.image_symmetries``: the DESIGN.md
setup has the 8 symmetries of the square, a bulb off the axis leaves one mirror or none),
every Monte Carlo image is averaged over its mirror images before the ratio is taken
(``MsSettings.symmetry``): unbiased, and up to 8 times the paths for the same time (3.6×
in variance where the smoothing window already spans the mirror images:
tests/test_multiple.py). The maps are checked on the model's own noiseless image.

The pixels are weighted by the correction's noise too: Var(model) = S² Var(r̄)
from the spread of the batches, added to each pixel's variance (``corrected_problem``);
Var(r̄) is the mean over the pixel's ring about the bulb's image (``MsSettings.variance``,
since stop 28): the Monte Carlo excess is skewed, so a pixel's variance from a few
batches is large where its mean came out high, and weights from it favoured the pixels
whose excess came out low (see "Where multiple scattering dominates").
Without it, far pixels — where the map is noisiest, with the heavy tail of near misses of
the bulb — pulled σs 8–12 % low on Monte Carlo photos of shampoo at the truth's own map
(presumably the bias of least squares with a noisy multiplicative model, whose noise
term grows with the fitted amplitude); with it, σs within 0.3–4 % and the correction's
part of σt's std from 10–12 % to 7 % (64×64, 512 paths per pixel). Below 50 % multiple
scattering the weights of the first fit are kept for the rest of the iteration (weights re-estimated from every fit's
residuals made the map jitter). The weighting has a price where the
correction's noise is white and the excess sharp near the bulb (tests/test_multiple.py's
stand-in: σs 1.2–1.5 % off with it, 0.4 % without; it downweighs the bright pixels by the
bulb, where the ratio is not smoothed), hence ``MsSettings.weigh_noise``.

Measured before stop 28 (per-pixel variance, no dominant regime; benchmarks/RESULTS.md,
"Beyond single scattering"; Monte Carlo photos, 64×64,
8192 paths per pixel; corrections averaged over the tank's 8 mirror symmetries; κ free,
the default since stop 21). With the box-mean model pixels (``model.render``, threshold 0.1)
and 512 paths per pixel per correction, 12 of 15 channels met the targets, corrected fits
42–112 s: apple juice (1–2 %) σs within 1.4 %, σt −3.0 % in G (the single fit's too, 1.5 of
its std); shampoo and espresso (22–26 %) σs within 2.9 % and σt within 1.4 % from σs 19–22 %
low, with σs's std 1.8–2.8 %; regular milk (197–304 %) σs −5.7/+0.9/−10.3 % and lowfat milk
(98–183 %) +0.1/−9.0/−2.5 %, their σs's std 9–33 %: within 3 % by chance, not measured.
Re-fitted from the same photographs with other correction seeds: shampoo 3/3 at seeds 5021
and 6021 (σs −3.0…+1.5 %), espresso 3/3, 3/3 and 1/3 at 21, 5021 and 6021 (σs −4.8 % in R
and G, 1.4 and 2.4 std), apple juice 2/3 twice (G's σt −3.0 %); the milks' σs −17…+22 %
(regular milk B −17 % ± 7 %, lowfat R +22 % ± 12 %). With 1024 paths per correction
(`dilumen fit`'s default): 11 of 15, 9 of them with σs's and σt's std within 3 % (apple juice,
shampoo, espresso: σs within 2.3 %, its std 1.6–2.1 %), corrected fits 86–187 s; at other
seeds of 1024 paths, 8 of 12 channel-runs (B σs +3.3…+8.5 %). So at 20–26 % the 3 % target
is met at about 1.2 of σs's std: mostly, not reliably. Over those 24 re-fits of
shampoo and espresso (512 and 1024 paths) σs's error follows the fitted κ with a correlation
of 0.90, 58 % per unit of κ, every error beyond 3 % at |κ| > 0.05: where the map's noise
reaches σs, it does so through κ (κ's prior std is 1, ``MsSettings.kappa_std``). A prior std
of 0.03 moved espresso's worst runs only from +8.5 to +6.7 % and +6.4 to +5.1 % (B; κ held at
~3 of its std): the photograph and the map demand that κ, whose cause is the map's fall-off
error in those draws, so the prior stays wide. (Before, at threshold 0.07 and at the stop-24 model: 7 of 15, espresso R +5.5…+6.7 %
and B −4.1…−5.1 %, 2–2.7 std, on the same photographs.) And B, the channel with the most
multiple scattering (25 %) and the lowest g, came out high at 1024 paths: espresso's B σs
over six correction seeds (the bench's 221, 5021…9021) +0.1/+6.4/+8.5/+4.3/+2.3/+4.1 %, mean
+4.3 % (standard error 1.2 % from the seeds alone), on Mitsuba's photograph +3.9 % over four,
while R and G at seeds 7021–9021 stay within −0.5…+1.5 %; κ is high in the same runs
(0.05–0.14). The six share one photograph, whose own noise (B's std ~1.3 %) they do not
average, and from maps rendered at the truth the corrected fit of that photograph gives B
+1.4 % (eight maps of 1024 paths, standard error 0.7 %; R −2.5, G −1.2 %) and +3.1 ± 1.4 %
(one of 8192): most of the offset is there at the truth, and the iteration (gain ~0.2) adds
about a point. Two photographs, both ~4 % high in B, suggest a bias of that size; but on
two other Monte Carlo photographs (4096 paths, no camera) from two truth maps of 4096 paths
each, B came out +1.0/+3.5/−0.1/+2.1 % and R and G as high (means +2.0/+1.8/+1.6 %): not B's
alone, and not established.
Over 10 seeds of one 512-path correction at espresso's truth σs spreads by 3.0–4.8 %, and
the reported Monte Carlo std is 1.1–1.4× smaller than that spread: the map's heavy tail.
At espresso's truth, with the map fixed: six photographs (2048 paths per pixel) scatter in
σs by 1.3/1.6/0.9 % against a reported data std of 1.5/1.4/1.3 % (calibrated); four maps of
4096 paths scatter it by 0.8–2.0 % against a reported Monte Carlo std of 1.2–1.4 %; κ fixed
at 0 there moves σs by −1…−5 points (κ free absorbs the photographs' Monte Carlo noise far
from the bulb, κ = 0.01–0.10), the bench photograph's within 2 % either way. From the truth's own correction
(512 paths per pixel) regular milk fits to σs −6.1…+3.6 % over 4 seeds (κ free); with the
plain window, before the ring profile, −12…−19 %. On Mitsuba 3's
photographs of espresso (RESULTS, "Fits of Mitsuba 3 photographs", 128 seeds of 512 paths;
1024 paths per correction) σs comes out +0.4/+5.8/+2.3 % (2.9 std in G), and with the
correction seeds 5021, 6021, 7021 +0.6/−0.6/+5.9, +1.1/+0.6/+5.5, +3.2/+2.1/+1.9 %: 8 of 12
channel-runs within 3 %, as on our renderer's photograph at the same paths, with B high on
both (means over the four: +1.3/+2.0/+3.9 %); σt within 0.5 %, g within 0.002, from a
single-scattering fit 18–21 % low. (From 8 seeds, whose heavy-tailed mean lay below Mitsuba's
true glow away from the bulb, it had come out 13–23 % high.) fit.result warns above 50 %.
`dilumen fit`'s 2048 paths per correction (1024 until stop 34; ``fit_settings``): at 1024 the
map's noise was 64–85 % of σs's variance on the bench's shampoo and espresso (σs's std
1.4–2.4 %, 1.1–2.0 % of it the map's), and on the 128×128 photograph of espresso B came out
−3.4 % ± 1.4 % (−1.8, −0.7 % at two other correction seeds); at 2048 σs's std is 1.2–1.8 %
(64×64 and 128×128) and espresso's B +0.2 / −0.5 % at two seeds. The twelve channel-fits of
shampoo and espresso at 2048 (both resolutions) average σs +1.7 % (+0.8 % at 1024; B's high
runs above): a bias of about one std at 22–26 %, which the reported std did not carry. It was
κ's (stop 35, κ's bullet above): with κ = 0 σs's mean error is −0.0…+0.5 %.

Where multiple scattering dominates (stop 28; the bench's lowfat-milk photograph, 91-179 %):
when the quick look finds multiple scattering above ``dominant_above`` (50 %) of the glow in
a channel, every channel is fitted by ``dominant_settings``: the excess's slopes from the
derivative tallies, κ = 0, σa ≥ 0 (``absorption_floor``), the window 0.7, the pixels'
weights from every fit's own residuals, and corrections of 4, 8, 16, 32, 64 batches of
256 paths (``dominant_batches``, `dilumen fit --ms-dominant-batches`, ``--ms-dominant-spp``: 1024
paths per correction, growing to 16384; 4, 8, 16, 16, 16 until stop 41, below). Why each:
- σs's scaling alone (the default below 50 %) is right at the truth's map (σs +3.5/−1.9/
  +1.9 % from one of 16384 paths) but the iteration's gain is 0.4-1.3 there: the fixed point
  is not pinned, and σs's std was 7-58 %. The tally slopes make the gain ~0 (from a map at
  0.9 σs, 0.01-0.36), so the photograph pins it; with κ free they failed (κ reshapes S, and
  with it M = S·r, a freedom the physics does not have: σs −25…−48 %).
- The bulb does not pin σt: at 64×64 it covers four pixels, 45 % each, and the glow in
  front of it is 40 % of their light, so σs and σt can move together along a valley. Maps
  of 2 × 2048 paths at the truth sent σs 7-35 % low with σt 10-49 % low, σa = σt − σs
  down to −0.14 σt (the truth's 0.0002-0.0006 σt): the floor σa ≥ 0 (physics; the MCMC's
  prior has it) closes that side, −35 → −18 % at worst.
- The rest was the weights. With the variance of each pixel's ratio from two batches the
  same maps gave σs −7…−35 %; the ratio (not the slopes) carries it: the slopes of 16
  batches with the ratio of 2 left σs at −43…+13 %, the ratio of 16 with the slopes of 2
  within 4.8 %. With the ring mean of that variance (and the floor), σs came out −3.8/
  −3.4/−0.7 % on average over eight maps of 2 × 2048 paths (rms 4.5/4.7/1.1 %), −1.1/−1.0/
  −0.4 % over four of 4 × 2048 (rms 1.5/1.2/0.4 %; σt rms 1.3/1.3/0.2 %, g within 0.003),
  −0.1/−0.4/−0.2 % from 16. (A 32-pixel correction of 4096 paths, a quarter the cost, gave
  −6.9/−6.3/−2.6 %: the noise that counts is the rings', so the total paths.) On espresso
  (22-26 %) the ring variance changes little (σs's rms over eight truth maps of 1024 paths
  3.9/2.5/2.3 → 3.6/2.5/2.3 %) and the tally slopes with κ = 0 do worse there (−10/−7/−6 %),
  hence the switch at 50 %.
- The iteration so, from the similarity start (σs −9/−11/−5 %): σs −0.3/−0.05/−0.3 %, σt
  +0.6/−0.2/+0.1 %, g within 0.0013 after five corrections (σs's std 2.0/1.1/0.8 %), in
  503 s on 2 cores: above the 5 minutes asked, and the fifth move (0.53 std) did not yet pass
  the stopping rule. With the weights of the first fit kept (as below 50 %), R wandered to
  +17…+19 % at the fifth correction along the same valley on its σa > 0 side.
- The benchmark (RESULTS, "Beyond single scattering", `dilumen fit`'s default 1024 paths):
  15 of 15 channels within the targets, all with σs's and σt's std within 3 %: regular
  milk (197–304 %) σs −0.1/+0.4/−0.1 %, σt within 0.5 %, g within 0.002, converged in 4
  corrections, 354 s (277 s with ``_render_batches``); lowfat milk (98–183 %) σs −0.8/−0.6/−0.4 %,
  σt within 0.7 %, g within 0.002, 5 corrections (the fifth still moved), 411 s (330 s); apple juice, shampoo and espresso
  (the σs scaling, with the ring variance) within 3.0 %, espresso's B −0.4 %.
  At the correction seed 5021: regular milk σs −0.25/+0.22/−0.10 %, σt within 0.4 % (564 s,
  converged in 5); lowfat milk σs −1.2/−1.4/+0.05 %, σt within 1.44 % (452 s, not converged).
- On Mitsuba 3's photograph of lowfat milk at 16 ml (RESULTS, "Fits of Mitsuba 3
  photographs"; 128 seeds of 512 paths): σs −1.7/−0.7/−0.6 %, σt −1.2/−0.2/−0.3 %, g within
  0.001 (323 s, the batches rendered three at a time, ``_render_batches``); at seed 5021 σs
  −0.7/−1.0/−0.3 %. Not an error our two renderers share, then.
- The time is the Monte Carlo's: 251 of 266 s in a run of 4, 8, 12, 12, 12 batches on the
  bench's lowfat photo (5.2 s a batch of 256 paths per pixel at 64×64). That schedule gave
  σs −1.6/−1.1/−0.1 % there in 316 s, regular milk −0.2/+0.3/−0.2 % in 196 s (3
  corrections); without pooling (``pool_within`` 1) lowfat wandered by the 12-batch maps'
  noise, R −9.8 %. The default stayed 4, 8, 16 (16, 16): the accuracy is the pooled paths'.
- The quick look sees the share at the single-scattering estimate, which is low where the
  share is high (its σs is): espresso at 18.5 ml (`dilumen plan`'s recommendation, 58–64 %
  at the truth) looked below 50 %, and fitted in the σs scaling came out σs +15/+23/+8 %
  (± 8–13 %, gain 0.3–0.46). So a correction whose own share is above ``dominant_above``
  switches the fit to this regime, and is rendered again in it (stop 29): σs −0.5/−2.3/−1.1 %,
  σt within 0.9 %, g within 0.003, in 265 s (the single-scattering fit 34–36 % low).
- Lowfat milk's σs came out low in 17 of 18 channel-runs over six fits (mean −0.9 %, R
  −2.6…−0.3 %, within R's std of 2 %). Not for want of corrections: allowed eight, the bench's
  photo stopped after seven (moves within the Monte Carlo noise) at σs −1.6/0.0/−0.3 %, R's
  iterates from the fifth on −1.3, −2.0, −2.3, −1.6 %, in 817 s. Open: the photographs' and the
  maps' heavy tails far from the bulb (a mean of few paths lies below the true one there, as
  on Mitsuba's photographs) are the suspects.
- Found (stop 33): the bulb's pixels. Here every fit weighs its pixels by its own residuals
  (``fit.lsq.estimate_excess_noise``), and at 64×64 the bulb's four partly covered pixels,
  of like level, were each other's neighbours: the misfit an estimate off in σt leaves there
  was read as their noise and weighed them out, so σs and σt slid together along the valley
  that the bulb closes. Espresso at 18.5 ml (seed 42; R's bulb pixels 3-5 % below the model,
  their excess std 7 % of their level against the camera's 1 %): R −4.4 % in σs and σt
  after five corrections, iterates −8.1, −7.7, −6.5, −4.4 % — the approach from below. Those
  pixels now get the glow's relative excess around them: R −0.9 / −0.4 %, iterates −3.3,
  −1.8, −0.3, −0.9 %, converged at the fifth, σs's std 1.2 % (2.5 %); lowfat milk's bench
  photograph σs +0.0 / −0.4 / −0.4 % (−0.8 / −1.2 / −0.5 % before), seed 27's R −2.6 % (−3.4 %).

Monte Carlo noise of the correction reaches the estimates and is reported: the paths
are rendered as ``batches`` independent seeds; each batch's own ratio r_b, to first
order, moves the optimum by δq_b = (JᵀJ)⁻¹ Jᵀ w (model(r_b) − model(r̄)) (one Gauss–Newton
step from the converged fit), and the covariance of the estimate from r̄, the mean of the
batches, is that of the δq_b over the number of batches. It is added to the Laplace
covariance and reported as ``mc_std``.

The map's noise also pulls the fit (stop 39): least squares against a model that carries a
noisy map is biased toward the parameters that shrink the noise term, σs low by an amount
∝ 1/N with the map's N batches (errors in variables). That was part of the approach from
below where multiple scattering dominates (lowfat milk at 8.39 ml:
R's σs −5.7, −4.4, −3.0, −2.7, −2.0 % as the pool grew from 8 to 72 batches; fits from maps at
the truth −4.9 % at 6 batches, −2.3 % at 12, −1.6 % at 24). Every corrected fit's estimate is
its optimum less that pull to second order (``map_noise_bias``, ``MsSettings.debias``); the
jackknife's estimate of the rest is reported beside it (``jackknife_bias``). Not all of it:
with the pull subtracted R's σs still sits 1.4–4.5 % low at 8.39 ml over four photographs,
and on one of them, allowed 9 corrections, it plateaued at −3.1…−4.5 % from the 2nd to the
6th: the iteration's fixed point lies below the fit from a map at the truth (README).

Stop 40 measured F itself there (photograph seed 41; maps of 16 batches, 4 with the tallies,
rendered at the truth with σs scaled, σa kept, from the same seeds). R's σs came out −3.3 /
−2.2 / −1.6 % at 0.97 / 1.00 / 1.03 σs, a gain of 0.29 (G 0.10, B 0.01; with the tallies in
all 16 batches 0.32 / 0.12 / 0.0); at 0.9 and 1.1 σs over four other map seeds 0.10-0.19 in R,
−0.03…+0.08 in G and B. ``fixed_point_gain`` reports 0 there, for the model's slopes are the
tallies'. Most of that gain is the weights from the fit's own residuals: with the truth map's
weights kept, R's gain was −0.02, and the maps' change through fixed weights
(``_linear_response``) gives 0.09. And F at the truth is low by the map's paths: less the pull,
R / G / B −0.9 / −2.0 / −0.5 % over four maps of 16 batches (R −2.3…+0.8 %), +0.5 / −0.4 /
+0.0 % from the one map of all 64 (the pull took away 71 / 35 / 54 % of it; the ratio's radial
profile, estimated from the same batches, −0.3 / −0.3 / −0.1 points of the rest). So R's plateau is F's map
bias at the late maps' 16-32 batches, through a gain of 0.1-0.3 that the reported std does
not carry. Tried and dropped: the excess noise measured as the residuals' scatter about their
local mean (the smooth misfit left out of the weights): R's gain fell to 0.05, but in the
iteration lowfat milk at 16 ml came out R −4.3 % and −12.5 % ± 5.7 % on two photographs (−1.7
and −1.2 % before): the misfit's weights hold R in the valley where σs and σt move together.
More paths in the late maps (corrections of 4, 8, 16, 32, 64 batches, the late pool 96
against 32; the default since stop 41, ``DOMINANT_BATCHES``): bench_plan's eight photographs gave at 8.39 ml rms σs / σt / g
0.8 % / 0.6 % / 0.0011 (R −0.5…−2.3 %, 12 / 12 / 11 of 12 within their 90 % intervals) and at
16 ml 0.8 % / 0.8 % / 0.0014 (12 / 12 / 9), in 406-561 s per 64×64 image on a machine where the
schedule before (4, 8, 16, 16, 16) took 243-310 s (README). Two more photographs of each
(stop 41): R's σs +0.6 and −3.6 % at 8.39 ml (2.1 std: R over the six −3.6…+0.6 %, mean −1.2 %),
−1.7 and −0.7 % at 16 ml (mean −0.9 %): R, the channel of least share in the regime, is still
low by about 1 %, ~0.6 std, with the late pool of 96 batches. Where the schedule is gone through
needlessly: regular milk (197-304 %) took five corrections, 516 s, for what three gave in 206 s
(σs within 0.5 % either way). Since stop 48 the schedule's batches matter only until the iteration
has converged: the next correction then has the batches that complete the map's pool to
``dominant_pool_of`` (the schedule's last two together, 96), and the iteration stops once the
pool holds them (``completing_pool``). Regular milk's bench photograph, converged at the 3rd
correction, then renders 72 batches in a 4th and stops (100 batches in 4 corrections against
124 in 5): σs −0.13 / +0.56 / −0.01 %, σt −0.21 / +0.62 / −0.11 % against −0.19 / +0.43 / −0.04
% and −0.27 / +0.56 / −0.14 %, 356 s against 419 s for the whole schedule on the same machine
the same hour.

The linear response holds the fit's weights and takes one Gauss–Newton step; the fit does
more (it re-weighs the pixels by the map's spread, and where multiple scattering dominates
by its own residuals; the map's ring profile is a ratio of noisy sums), and its response
to the map's noise was measured larger (stop 31): at lowfat milk's truth, four independent
maps of 16 batches scattered σs by 2.2/1.7/0.6 % (R/G/B) against a linear-response std of
1.5/0.8/0.5 %, and the two halves of each map, fitted apart, by 2.1/1.3/0.7 % (rms of half
their difference) — which is why moves between pooled maps had exceeded their predicted
noise 2-3 times (stop 30). So once a map pools two or more corrections, a delete-a-group
jackknife of the whole fit (``jackknife_inflation``: its batches dealt into 4 groups, the fit
repeated without each, 8-10 s where multiple scattering dominates) measures per channel the
factor on the variance beyond the linear response, at least 1, and ``cov_mc`` is scaled by
it. On those four maps it gave 1.0/1.4/5.7/1.5 (R), 1.1/1.0/1.7/3.6 (G), 2.8/1.0/1.0/1.0 (B):
an rms std of 2.7/1.2/0.6 % against the spread's 2.2/1.7/0.6 % (three degrees of freedom each,
noisy both). With it, lowfat milk's bench photograph converged at the 4th correction (seed 421)
and at the 5th (seed 5021), neither before, at unchanged estimates; the benchmark's coverage
of g's 90 % interval went from 12 to 14 of 15 channels. The same maps explain lowfat milk's drift (stop 30): it is not a gain of the
iteration but the map's bias at few paths — the fit from a map rendered at the truth came
out at R σs −5.1, −4.1, −9.1, −5.2 % (16 batches) and lower still from each half (by 0.6-2.8
points), and the iterates' approach, R −8.3, −4.4, −2.3, −0.8 %, follows the pool's growth
(16, 32, 48 batches), not the distance from the fixed point. (An Aitken extrapolation of the
iterates, tried, changed R's fourth fit by 0.4 points: F hardly depends on where its map was
rendered, as the tallies' slopes say.) The far excess riding on rare paths — the mean of few
lies below the true one — is the suspect, as on Mitsuba's photographs.

The estimate is the iteration's fixed point q̂ = F(q̂), F the fit to the map rendered at
its argument, and a disturbance ε of F (the photo's noise, the map's) moves a fixed point
by (I − G)⁻¹ ε, G = ∂F/∂q₀ (``fixed_point_gain``): the covariance of one fit, data's and
Monte Carlo's, is carried through (I − G)⁻¹ (``through_fixed_point``) and the factor by
which that widens the std of σs, σt and g is reported (``std_inflation``) with G's largest
|eigenvalue| (``fixed_point_gain``; fit.result warns above 0.5). G comes from the
renderer's derivative tallies, which say how the map moves with q₀ (∂ log r = a_k
∂ log σs₀ − a_L ∂σt₀ + a_g ∂g₀, in rings), minus what the model's own slopes already
follow, through the fit's linear response; `dilumen fit` renders with the tallies (1.3-1.45×
the Monte Carlo time since stop 44, 1.1-1.2× at stop 43, 1.8-1.9× before: a batch of 256 paths per pixel at 64×64, warm, took 5.8 s with them
and 3.0 s without on lowfat milk, 4.4 and 2.4 s on espresso; stop 31). Checked against
the corrected fits from maps rendered at the truth and at 0.9 σs with σt kept (the same seeds, the weights kept): F's σs moved by −1.3/−1.9/−1.2 %
on espresso, −1.1/−2.0/−1.8 % predicted; by −11.6/−9.3/−8.9 % on regular milk, −12.6/−11.2/
−11.4 % predicted, where G's largest eigenvalue is 0.86–1.18 — the neutral direction, and
there the fixed point is not pinned by the photograph, which the std now says. On the
benchmark (RESULTS, "Beyond single scattering") σs's std widens 0.98–1.27× up to 26 %
multiple scattering and 5–23× on the milks (regular milk: 9–20 %, its σs 10–12 % low); the
truth lies in the 90 % interval in 12 of 15 channels for σs (6 with F's own std), 13 for
σt, 13 for g (8); lowfat milk's G channel, at a gain of 1.01, is given σs ± 450 %: not
determined.

fit/ does not import the Monte Carlo renderer (data_synthetic is a sibling stage): the
caller passes a ``RenderAllOrders`` function (dilumen.cli builds it from
data_synthetic.montecarlo).
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from model import Medium, Scene
from model.scene import image_symmetries, with_resolution

from .lsq import (LsqResult, N_PRIORS, _jacobian_physical, _model_at, bulb_attenuation, fit_least_squares,
                  initial_guess, physical_std)
from .problem import FitProblem, ms_growth, predict_q

__all__ = ["MsSettings", "MsCorrection", "MsFit", "RenderAllOrders", "render_correction", "pool_corrections",
           "corrected_problem", "fit_with_ms_correction", "anderson_step", "moved_by", "correction_summary", "mc_covariance",
           "similarity_start", "fixed_point_gain", "through_fixed_point", "widen_draws", "unphysical_channels",
           "borrowed_start", "borrowed_sigma_t", "dominant_settings", "dominant_correction", "jackknife_inflation",
           "jackknife_refits", "jackknife_bias", "map_noise_bias",
           "fit_settings", "completing_pool", "dominant_pool_of", "licenses_completion"]

# Renders (scene, medium, source radiance (C,), paths per pixel, seed) → (glow with all
# orders, its single-scattering part), each (H, W, C) from the same paths, and, for
# ``MsSettings.derivatives``, their derivative tallies (H, W, C, 5): Σ c·k, Σ c·L, Σ c·G
# over the contributions c of two or more scattering events, Σ c·L, Σ c·G over those of one
# (k events, water path L in mm, G = Σ ∂ log p(μ_i)/∂g; data_synthetic.montecarlo._TALLIES).
RenderAllOrders = Callable[[Scene, Medium, np.ndarray, int, int], tuple]


KAPPA_FIXED = 1e-6  # κ's prior std in the corrected fit: κ = 0 (module docstring)
# Where multiple scattering dominates, the batches of the k-th correction: cheap early maps
# carry the estimate near the answer, the late ones (pooled, 96 batches) measure it. Since
# stop 41; 4, 8, 16, 16, 16 before, whose late pool of 32 batches left lowfat milk's R
# 1.4-4.5 % low at 8.39 ml (the map's bias through the fit's weights, module docstring).
DOMINANT_BATCHES = (4, 8, 16, 32, 64)


@dataclass(frozen=True)
class MsSettings:
    """Settings of the multiple-scattering correction.

    spp : Monte Carlo paths per pixel of the correction image, all batches together
    size : pixels across of the correction image
    batches : independent seeds, whose spread gives the correction's Monte Carlo noise
    window : largest std of the smoothing, in pixels of the correction image (``_smoothed``)
    max_iterations : corrections rendered at most
    tol : the iteration stops when σs, σt and g move by less than this many std
    seed : first seed of the batches
    mixing : depth of the Anderson mixing of the iterates (0: the plain iteration)
    jackknife : groups of batches of the delete-a-group jackknife that measures how much the
        pooled map's noise reaches the fit beyond its linear response (``jackknife_inflation``;
        0: the linear response alone)
    debias : subtract from every corrected fit the bias its map's Monte Carlo noise causes,
        to second order (``map_noise_bias``; False: report it only)
    jackknife_debias : subtract the bias that the jackknife finds left after that
        (``jackknife_bias``; False: report it only)
    pool_within : the batches of every correction rendered within this many std (σs, σt, g)
        of the latest estimate are pooled into its map (0: the latest correction alone)
    weigh_noise : weigh the pixels by the correction's Monte Carlo noise too (``corrected_problem``)
    derivatives : let the excess depend on σs, σt and g as the renderer's derivative tallies
        say (``fit.problem.ms_factor``); False: scaled with σs alone
    slopes : where the slopes of ``derivatives`` are taken: "rings" (ratios of sums over rings
        about the bulb's image, like the ratio's radial profile), "pixels" (per pixel, smoothed
        like the ratio) or "image" (the image's means)
    similarity_above : when a channel's multiple-scattering share at the single-scattering
        estimate (a quick render) exceeds this, all start from ``similarity_start`` (None: never)
    symmetry : average the Monte Carlo images over the setup's mirror symmetries
        (``model.scene.image_symmetries``: unbiased, the variance of that many times the paths)
    kappa_std : prior std of κ, the glow's own extinction (``fit.problem.predict_q``), in the
        corrected fit; ~0 (the default) fixes κ = 0, None keeps the problem's own (κ free)
    variance : the ratio's Monte Carlo variance in the pixels' weights (``weigh_noise``):
        "rings", its mean over the ring about the bulb's image a pixel lies in, or "pixels",
        each pixel's own (``MsCorrection.model_variance``)
    absorption_floor : σa ≥ 0 imposed on the corrected fit, a one-sided prior of this std
        relative to σs on σa < 0 (``fit.problem.FitProblem.absorption_floor``; None: not)
    dominant_above : when the quick look finds a channel's multiple-scattering share above
        this, every channel is fitted by ``dominant_settings`` (None: never)
    dominant_batches : there, the batches of the k-th correction (the last repeated), each of
        ``dominant_batch_spp`` paths per pixel (None: ``spp`` over the first's batches, so the
        corrections grow from ``spp`` to 16×; `dilumen fit` sets 256, ``fit_settings``: 1024 → 16384), so that
        cheap early maps carry the estimate near the answer and the pooled late ones measure it
    dominant_pool : there, once the iteration has converged on at least a sixth of this many
        batches (``licenses_completion``), the next correction has the batches that complete
        the pool of its map to this many (``completing_pool``), and the
        iteration stops once the pool holds them (or after the schedule's last correction;
        None: the schedule's last two corrections together, ``dominant_pool_of``; 0: the
        schedule alone, to its end)
    tally_batches : batches of each correction rendered with the derivative tallies, which
        take 1.3-1.45× the time (stop 44; 1.1-1.2× at stop 43, 1.8-1.9× before; the slopes, ratios of ring sums, need
        fewer paths than the ratio's map); the rest without (None: all, and ``DOMINANT_TALLY_BATCHES`` in
        ``dominant_settings``)
    """

    spp: int = 256
    size: int = 128
    batches: int = 8
    window: float = 3.0
    max_iterations: int = 5
    tol: float = 0.1
    seed: int = 0
    mixing: int = 0
    jackknife: int = 4
    debias: bool = True
    jackknife_debias: bool = False
    pool_within: float = 4.0
    weigh_noise: bool = True
    derivatives: bool = False
    slopes: str = "rings"
    similarity_above: float | None = 0.5
    symmetry: bool = True
    kappa_std: float | None = KAPPA_FIXED
    variance: str = "rings"
    absorption_floor: float | None = None
    dominant_above: float | None = 0.5
    dominant_batches: tuple[int, ...] = DOMINANT_BATCHES
    dominant_batch_spp: int | None = None
    dominant_pool: int | None = None
    tally_batches: int | None = None


DOMINANT_TALLY_BATCHES = 4  # batches of a correction with the derivative tallies where multiple scattering dominates


def dominant_settings(settings: MsSettings) -> MsSettings:
    """The correction's settings where multiple scattering dominates the glow (module
    docstring, "Where multiple scattering dominates"): the excess's slopes from the
    derivative tallies, κ = 0, σa ≥ 0, the narrow window."""
    # The tallies (1.3-1.45x a batch's time since stop 44; 1.8-1.9x at stop 31) in 4 batches of each correction: lowfat milk's bench
    # photograph, 4, 8, 16, 16, 16 batches, came out as with them in all (σs −0.8/−1.2/−0.5 %,
    # converged at the 4th), in 335 s against 373 s (stop 31).
    tally = DOMINANT_TALLY_BATCHES if settings.tally_batches is None else settings.tally_batches
    return dataclasses.replace(settings, derivatives=True, slopes="rings", kappa_std=KAPPA_FIXED, absorption_floor=1e-3,
                               window=min(settings.window, 0.7), variance="rings", weigh_noise=True,
                               tally_batches=tally)


def fit_settings(spp: int, size: int, seed: int, dominant_batch_spp: int,
                 dominant_batches: tuple[int, ...] = DOMINANT_BATCHES,
                 dominant_pool: int | None = None) -> MsSettings:
    """The settings of `dilumen fit --multiple-scattering correct` (``--ms-spp``, ``--ms-size``,
    ``--seed``, ``--ms-dominant-spp``, ``--ms-dominant-batches``, ``--ms-dominant-pool``;
    defaults in dilumen.cli), and of the fit `dilumen plan` plans for: corrections of ``spp``
    paths per pixel in 8 batches; where multiple scattering dominates, ``dominant_batches``
    (4, 8, 16, 32, 64, the last repeated) batches of ``dominant_batch_spp``
    (``dominant_correction``), converged those that complete a pool of ``dominant_pool``
    (``completing_pool``)."""
    return MsSettings(spp=spp, size=size, seed=seed, dominant_batch_spp=dominant_batch_spp,
                      dominant_batches=tuple(dominant_batches), dominant_pool=dominant_pool)


def dominant_correction(settings: MsSettings, it: int) -> MsSettings:
    """The settings of the ``it``-th correction (from 1) where multiple scattering dominates:
    ``dominant_batches[it - 1]`` (the last repeated) batches of ``dominant_batch_spp`` paths
    per pixel (None: ``spp`` over the first's batches)."""
    per_batch = (settings.dominant_batch_spp if settings.dominant_batch_spp is not None
                 else max(settings.spp // settings.dominant_batches[0], 1))
    batches = settings.dominant_batches[min(it, len(settings.dominant_batches)) - 1]
    return dataclasses.replace(settings, batches=batches, spp=batches * per_batch)


POOL_TO_COMPLETE = 6  # a convergence on 1/6 of the pool licenses its completion (``licenses_completion``)


def licenses_completion(converged_on: int, settings: MsSettings) -> bool:
    """Whether a convergence found on a pool of ``converged_on`` batches lets the next
    correction complete the pool (``completing_pool``) where multiple scattering dominates:
    only from a sixth of ``dominant_pool_of`` on (16 of 96 batches; the schedule's 3rd
    correction alone). Below, the schedule goes on to its end. The maps of the first
    corrections are so noisy that a move between them says little: lowfat milk at 16 ml,
    seed 31, converged at the 2nd correction on 12 batches; the correction that completed the
    pool moved 3.3 std (within the small pool's noise) and the fit stopped there, R's σs
    −4.8 % ± 2.0 %; with the whole schedule −2.5 % ± 1.9 % (stop 49)."""
    pool = dominant_pool_of(settings)
    return pool > 0 and converged_on * POOL_TO_COMPLETE >= pool


def dominant_pool_of(settings: MsSettings) -> int:
    """The batches that the final map pools at least where multiple scattering dominates
    (``MsSettings.dominant_pool``; 0: none asked). By default the schedule's last two
    corrections together, 96 batches for ``DOMINANT_BATCHES``: the late pool of stop 41's
    schedule, which took lowfat milk's R from 1.4-4.5 % low at 8.39 ml (a late pool of 32,
    4, 8, 16, 16, 16) to within the targets (module docstring). Regular milk, converged at
    the 3rd correction, had gone on to render 32 + 64 batches where 72 complete that pool."""
    if settings.dominant_pool is not None:
        return settings.dominant_pool
    return int(sum(settings.dominant_batches[-2:]))


def completing_pool(this: MsSettings, pooled: int, pool: int | None) -> MsSettings:
    """The correction ``this`` (``dominant_correction``) resized to the batches that complete
    a pool of ``pooled`` batches to ``pool``, fewer or more than the schedule's (unchanged
    where the pool is complete already, or ``pool`` is None or 0): once the iteration has
    converged, the later maps only average the map's noise down, and the map's bias, ∝
    1/batches, asks for the pool's batches, not for the schedule's steps (module docstring)."""
    if not pool or pooled >= pool:
        return this
    per_batch = this.spp // this.batches
    return dataclasses.replace(this, batches=pool - pooled, spp=(pool - pooled) * per_batch)


@dataclass
class MsCorrection:
    """The correction rendered at one estimate (``fit.problem.ms_factor``)."""

    at: np.ndarray  # (C, 3) σs₀, σt₀, g₀ it was rendered at
    ratio: np.ndarray  # (C, P) r₀ = smooth(M / S), all batches
    batch_ratio: np.ndarray  # (B, C, P) the same from each batch alone
    slopes: np.ndarray  # (C, 3, P) a_k, a_L, a_g: the derivatives of log r (``ms_factor``)
    share: np.ndarray  # (C,) the share multiple scattering adds to the glow, image sums
    seconds: float
    single_glow: np.ndarray  # (C, P) the model's single-scattered glow S at that estimate
    symmetries: int = 1  # mirror images of the setup its Monte Carlo images were averaged over
    image_shape: tuple[int, int] | None = None  # (h, w) of its Monte Carlo images (the photo's or coarser)
    # (C, 3, P) a_k, a_L, a_g from the derivative tallies in rings, whatever ``slopes`` the
    # model uses (None: the renderer gave no tallies); ``fixed_point_gain`` compares the two
    tally_slopes: np.ndarray | None = None
    # (P,) the ring about the bulb's image, one photo pixel wide, of every photo pixel, over
    # which ``model_variance`` averages the ratio's variance (None: per pixel)
    rings: np.ndarray | None = None

    @property
    def sigma_s0(self) -> np.ndarray:
        return self.at[:, 0]

    @property
    def ratio_variance(self) -> np.ndarray:
        """(C, P) Var(r̄), the Monte Carlo variance of the ratio, from the spread of the
        batches: per pixel, or with ``rings`` its mean over the ring about the bulb's image
        that the pixel lies in (``_ring_means``)."""
        b = len(self.batch_ratio)
        var_r = np.var(self.batch_ratio, axis=0, ddof=1) / b if b > 1 else np.zeros_like(self.ratio)
        if self.rings is not None:
            var_r = _ring_means(var_r, self.rings, self.single_glow > 0)
        return var_r

    @property
    def model_variance(self) -> np.ndarray:
        """(C, P) variance of the corrected glow due to the Monte Carlo noise of the ratio,
        S² Var(r̄) (``ratio_variance``)."""
        return self.single_glow**2 * self.ratio_variance

    @property
    def terms(self) -> np.ndarray:
        """(C, MS_TERMS, P) the rows of ``fit.problem.ms_factor``."""
        c, p = self.ratio.shape
        const = np.stack([np.log(self.at[:, 0]), self.at[:, 1], self.at[:, 2]], axis=-1)  # (C, 3)
        return np.concatenate([self.ratio[:, None], self.slopes, np.broadcast_to(const[:, :, None], (c, 3, p))], axis=1)

    def growth(self, q: np.ndarray) -> np.ndarray:
        """(C, P) r(q) / r₀ at q (C, 5): the model's own ``fit.problem.ms_growth``."""
        return np.asarray(jax.vmap(ms_growth)(jnp.asarray(q, float), jnp.asarray(self.terms)))


@dataclass
class MsFit:
    """The corrected fit and how it got there."""

    lsq: LsqResult  # the last fit, its covariance including the correction's Monte Carlo noise
    problem: FitProblem  # the corrected problem it solved (for MCMC and the diagnostics)
    single: LsqResult  # the single-scattering fit it started from
    correction: MsCorrection  # the last correction
    iterations: int  # corrections rendered
    history: list = field(default_factory=list)  # q (C, 5) of the start and of every iteration
    moved: list = field(default_factory=list)  # per iteration: largest move of σs, σt, g in std
    mc_cov: np.ndarray | None = None  # (C, 5, 5) covariance of q due to the correction's Monte Carlo noise
    stopped_by: str = "max_iterations"  # moved_below_tol | moves_within_monte_carlo_noise | max_iterations
    converged_at: int | None = None  # the first correction whose move lay below tol or within its MC noise
    pooled: int = 1  # corrections pooled into the last map
    derivatives: bool = False  # whether the excess's slopes came from derivative tallies (MsSettings)
    similarity: np.ndarray | None = None  # (C,) bool: channels started from ``similarity_start``
    borrowed: np.ndarray | None = None  # (C,) bool: channels started from ``borrowed_start`` (unphysical single fit)
    seconds: float = 0.0
    gain: np.ndarray | None = None  # (C, 5, 5) ∂F/∂q₀ at the last fit (``fixed_point_gain``; None without tallies)
    std_inflation: np.ndarray | None = None  # (C, 3) std of σs, σt, g at the fixed point / F's own
    cov_one_fit: np.ndarray | None = None  # (C, 5, 5) the last fit's own covariance (its map fixed; ``widen_draws``)
    dominant: bool = False  # fitted by ``dominant_settings`` (the quick look found multiple scattering dominating)
    mc_inflation: np.ndarray | None = None  # (C,) ``jackknife_inflation`` of the last map (None: not measured)
    # (C, 5) ``map_noise_bias`` of the last fit, and the ``jackknife_bias`` left after it (None:
    # not measured); ``lsq.q`` is the fit's optimum less those subtracted (``debiased``,
    # ``jackknife_debiased``: MsSettings), ``lsq.model`` the optimum's
    mc_bias: np.ndarray | None = None
    mc_bias_left: np.ndarray | None = None
    debiased: bool = False
    jackknife_debiased: bool = False

    @property
    def subtracted(self) -> np.ndarray:
        """(C, 5) what was subtracted from the fit's optimum to give ``lsq.q``."""
        out = np.zeros_like(self.lsq.q)
        if self.debiased and self.mc_bias is not None:
            out = out + self.mc_bias
        if self.jackknife_debiased and self.mc_bias_left is not None:
            out = out + self.mc_bias_left
        return out

    @property
    def converged(self) -> bool:
        """Whether a move lay below ``MsSettings.tol`` or within its Monte Carlo noise (the
        iteration may have gone on from there to average that noise)."""
        return self.converged_at is not None

    @property
    def mc_std(self) -> np.ndarray:
        """(C, 5) standard deviations of q due to the correction's Monte Carlo noise."""
        return np.sqrt(np.maximum(np.einsum("cii->ci", self.mc_cov), 0.0))


def medium_at(q: np.ndarray) -> Medium:
    """The HG medium of an estimate q (C, 5); a σa below 0 rendered as 0."""
    return Medium.hg(np.maximum(q[:, 0], 0.0), q[:, 1], np.tanh(q[:, 2]))


def _distance(shape: tuple[int, int], centre: tuple[float, float]) -> np.ndarray:
    """(h, w) distance of every pixel's centre from ``centre`` (row, column), in pixels."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    return np.hypot(rows + 0.5 - centre[0], cols + 0.5 - centre[1])


def _smoothed(img: np.ndarray, window: float, centre: tuple[float, float]) -> np.ndarray:
    """(H, W, C) smoothed by a Gaussian whose std grows with the distance d from the bulb's
    image ``centre`` (row, column): d / 4 pixels, at most ``window``. Multiple scattering is
    sharp near the bulb (double scattering with two forward bounces peaks on its line of
    sight) and bright, hence precise, there; it is faint and smooth far from it, where the
    Monte Carlo noise needs the wide window (a fixed 1.5-pixel window moved σs by 30–90 %
    at 100 % multiple scattering)."""
    from scipy.ndimage import gaussian_filter

    h, w = img.shape[:2]
    rows, cols = np.mgrid[0:h, 0:w]
    want = np.clip(_distance((h, w), centre) / 4.0, 0.0, window)
    levels = np.unique(np.concatenate([[0.0], np.linspace(0.5, window, max(int(2 * window), 1))]))
    blurred = np.stack([img if s == 0 else gaussian_filter(img, sigma=(s, s, 0), mode="nearest") for s in levels])
    # Per pixel, linear between the two levels that bracket the std it wants.
    j = np.clip(np.searchsorted(levels, want) - 1, 0, len(levels) - 2)
    f = np.clip((want - levels[j]) / (levels[j + 1] - levels[j]), 0.0, 1.0)[..., None]
    return (1 - f) * blurred[j, rows, cols] + f * blurred[j + 1, rows, cols]


def _render_batches(render: RenderAllOrders, scene: Scene, medium: Medium, radiance: np.ndarray, spp: int,
                    seeds: list, plain: int = 0) -> list:
    """``render`` at every seed, a few at a time: a Monte Carlo run ends on a tail of few
    live paths, during which the cores idle, and overlapping runs fill it (8 batches of 128
    paths of espresso at 64×64 on 2 cores: 21.5 s one after another, 16.9 s three at a
    time; each run's image is the same bit for bit). The last ``plain`` seeds are rendered
    without the derivative tallies (``render(..., tallies=False)``)."""
    from concurrent.futures import ThreadPoolExecutor

    def one(i):
        extra = {"tallies": False} if i >= len(seeds) - plain else {}
        return render(scene, medium, radiance, spp, seeds[i], **extra)

    workers = min(len(seeds), (os.cpu_count() or 1) + 1)
    if workers <= 1:
        return [one(i) for i in range(len(seeds))]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(one, range(len(seeds))))


def render_correction(problem: FitProblem, q: np.ndarray, render: RenderAllOrders,
                      settings: MsSettings = MsSettings(), seed: int | None = None) -> MsCorrection:
    """r₀(x) and the slopes of log r at the estimate q (C, 5), from ``settings.batches``
    Monte Carlo runs.

    r₀ = P · smooth(M / (S P)): M, the glow that orders above one add (Monte Carlo, all
    orders minus the single-scattering part of the same paths); S the model's own
    single-scattered glow at q, noiseless; P the radial profile of M / S (``_radial_profile``,
    from all batches). The ratio is what is smoothed (``_smoothed``) and interpolated to
    the photo's pixels: it varies slowly over the image (from a few per cent at the bulb to
    a multiple far from it), while M and S are both sharp near the bulb, where smoothing
    either of them, or a ratio of their local sums, biases c (by 2–5 % at 20–100 %
    multiple scattering: σs 2–30 % off).

    The slopes (``fit.problem.ms_factor``) come from the renderer's derivative tallies of
    all batches, each a ratio of smoothed sums: a_k = ⟨k⟩_M − 1, a_L = ⟨L⟩_M − ⟨L⟩_S,
    a_g = ⟨G⟩_M − ⟨G⟩_S, the means over the multiply (M) and singly (S) scattered light
    of its number of events, water path and phase score; where M is too faint to say, the
    image's own means (``settings.slopes``: per ring, per pixel or the image's). With ``settings.derivatives``
    False: 1, 0, 0. Whenever the renderer gives the tallies, their ring slopes are kept
    beside as ``tally_slopes`` (for ``fixed_point_gain``).

    Each run has ``settings.spp / settings.batches`` paths per pixel, the seeds ``seed``,
    ``seed`` + 1, ... (default ``settings.seed``)."""
    start = time.perf_counter()
    seed = settings.seed if seed is None else seed
    scene = problem.scene
    width, height = scene.camera.resolution
    k = max(max(width, height) / settings.size, 1.0)
    small = with_resolution(scene, (max(int(round(width / k)), 8), max(int(round(height / k)), 8)))
    medium = medium_at(q)
    radiance = np.exp(q[:, 3])
    spp = max(settings.spp // settings.batches, 1)
    plain = 0 if settings.tally_batches is None else max(settings.batches - settings.tally_batches, 0)
    runs = _render_batches(render, small, medium, radiance, spp, [seed + b for b in range(settings.batches)], plain)
    q_single = np.concatenate([q[:, :4], np.zeros((len(q), 1))], axis=1)  # κ = 0: the medium's own σt
    model, t = _model_at(dataclasses.replace(problem, ms_terms=None), q_single)
    ss = model - t * problem.reference  # (C, P) the model's single-scattered glow
    cov = np.asarray(problem.geom.bulb_coverage, float).reshape(problem.shape)
    rows, cols = np.mgrid[0:problem.shape[0], 0:problem.shape[1]]
    centre_f = tuple(float(np.sum(a * cov) / max(cov.sum(), 1e-300) + 0.5) for a in (rows, cols))
    if settings.variance not in ("rings", "pixels"):
        raise ValueError(f"MsSettings.variance: rings or pixels, got {settings.variance!r}")
    rings = np.floor(_distance(problem.shape, centre_f)).astype(int).ravel() if settings.variance == "rings" else None
    grids = _Grids.between(problem.shape, runs[0][0].shape[:2], centre_f, ss)
    ss_small = grids.single  # the same on the correction's pixels
    centre = grids.centre_small
    maps = _symmetries(small, ss_small) if settings.symmetry else [None]
    if len(maps) > 1:
        runs = [tuple(_symmetrised(a, maps) for a in r) for r in runs]
    top = np.max(ss_small, axis=(0, 1), keepdims=True)
    ok = ss_small > 1e-6 * top

    weight = _smoothed(ok.astype(float), settings.window, centre)

    def smooth(img):
        # normalised by the smoothed mask: no pull toward 0 at the tank's outline
        return np.where(ok, _smoothed(np.where(ok, img, 0.0), settings.window, centre) / np.maximum(weight, 1e-3), 0.0)

    # Unbounded: the excess far from the bulb is carried by rare paths with a large
    # contribution (near misses of the bulb), so one batch's pixel may hold 1000× its
    # single glow; a bound of 100× there dropped 30-65 % of the excess 16-40 pixels from
    # the bulb on lowfat milk (64 paths per pixel and batch) and pulled σt 50-80 % low.
    raw = [np.where(ok, (r[0] - r[1]) / np.where(ok, ss_small, 1.0), 0.0) for r in runs]
    # The ratio grows steeply and convexly with the distance from the bulb (regular milk:
    # from 0.3 to 16 over 20 pixels), and a Gaussian window raises a convex profile by
    # about ½σ²r'': it put the correction 6-12 % above the photograph's own excess 5-16
    # pixels out (and 6-12 % below it beyond 22) at the truth. So the radial profile is
    # taken out first — ring means, one pixel of the correction wide, from all batches —
    # and only the rest, which varies slowly, is smoothed; with the profile the same for
    # every batch, the ratio stays linear in each batch's image (the mean over batches and
    # the smoothing keep it unbiased). The profile is a function of the distance from the
    # bulb, evaluated at the photo's own pixels (``_Grids.profile``).
    profile = grids.profile(np.mean(raw, axis=0), ok)
    flat = profile.small > 0
    # Outside the tank's image the rest is held at the nearest pixel inside, so that its
    # bilinear interpolation to the photo's pixels along the outline mixes in no zeros.
    fill = _nearest_inside(ok)

    def ratio_of(ratio):
        rest = np.where(flat, ratio / np.where(flat, profile.small, 1.0), 0.0)
        return profile.photo * grids.to_photo(_filled(smooth(rest), fill))

    batch_ratio = np.stack([ratio_of(r) for r in raw])
    n_ch = len(q)
    slopes = np.zeros((n_ch, 3, ss.shape[1]))
    slopes[:, 0] = 1.0
    if settings.derivatives and len(runs[0]) < 3:
        raise ValueError("MsSettings.derivatives needs a renderer that returns the derivative tallies "
                         "(data_synthetic.montecarlo.render_glow_orders with tallies=True)")
    tally_slopes = None
    if len(runs[0]) >= 3:
        # the slopes are ratios of the tallies to M and S of the same paths: the batches with tallies
        tallied = [r for r in runs if len(r) >= 3]
        m_raw = np.mean([r[0] - r[1] for r in tallied], axis=0)  # M and the Monte Carlo S
        s_raw = np.mean([r[1] for r in tallied], axis=0)
        multiple, single = smooth(m_raw), smooth(s_raw)
        tallies = np.mean([r[2] for r in tallied], axis=0)  # (h, w, C, 5)
        sm = [smooth(tallies[..., i]) for i in range(tallies.shape[-1])]
        # image means, for where M is too faint to give its own
        m_sum, s_sum = np.sum(multiple, axis=(0, 1)), np.sum(single, axis=(0, 1))
        mean = [np.sum(a, axis=(0, 1)) / np.maximum(b, 1e-300) for a, b in
                ((sm[0], m_sum), (sm[1], m_sum), (sm[2], m_sum), (sm[3], s_sum), (sm[4], s_sum))]

        # Ratios of ring sums about the bulb's image: a_k grows outward (regular milk:
        # 1.4 by the bulb to 3.4 far from it, from renders at σs and 0.9 σs), which the
        # image's mean misses, and a ring sums hundreds of pixels' tallies.
        def ring(i, den, fallback):
            where = ok & (den > 0)
            fall = np.asarray(fallback, float)[:, None]
            return np.where(where.any(axis=(0, 1))[:, None], grids.rings(tallies[..., i], den, where), fall)

        a_k = ring(0, m_raw, mean[0]) - 1.0
        a_l = ring(1, m_raw, mean[1]) - ring(3, s_raw, mean[3])
        a_g = ring(2, m_raw, mean[2]) - ring(4, s_raw, mean[4])
        tally_slopes = np.stack([a_k, a_l, a_g], axis=1)
    if settings.derivatives:
        if settings.slopes == "rings":
            slopes = tally_slopes
        elif settings.slopes == "pixels":
            faint = multiple <= 1e-3 * np.max(multiple, axis=(0, 1), keepdims=True)
            dim = single <= 1e-6 * np.max(single, axis=(0, 1), keepdims=True)

            def local(i, den, low):
                return np.where(low, mean[i], sm[i] / np.where(low, 1.0, den))

            a_k = local(0, multiple, faint) - 1.0
            a_l = local(1, multiple, faint) - local(3, single, dim | faint)
            a_g = local(2, multiple, faint) - local(4, single, dim | faint)
            slopes = np.stack([_to_image(a, problem.shape) for a in (a_k, a_l, a_g)], axis=1)
        elif settings.slopes == "image":  # the image's own: Σ c·k / Σ c etc. over all pixels
            const = np.stack([mean[0] - 1.0, mean[1] - mean[3], mean[2] - mean[4]], axis=-1)  # (C, 3)
            slopes = np.broadcast_to(const[:, :, None], (n_ch, 3, ss.shape[1])).copy()
        else:
            raise ValueError(f"MsSettings.slopes: rings, pixels or image, got {settings.slopes!r}")
    glow = np.sum([r[0] for r in runs], axis=0).sum(axis=(0, 1))
    single_sum = np.sum([r[1] for r in runs], axis=0).sum(axis=(0, 1))
    share = np.where(single_sum > 0, glow / np.where(single_sum > 0, single_sum, 1.0) - 1.0, np.nan)
    return MsCorrection(at=_physical(q), ratio=np.mean(batch_ratio, axis=0), batch_ratio=batch_ratio, slopes=slopes,
                        share=share, seconds=time.perf_counter() - start, single_glow=ss, symmetries=len(maps),
                        tally_slopes=tally_slopes, image_shape=tuple(int(n) for n in ss_small.shape[:2]),
                        rings=rings)


@dataclass
class _Profile:
    """A function of the distance from the bulb's image, on both grids."""

    small: np.ndarray  # (h, w, C) on the correction's pixels
    photo: np.ndarray  # (C, P) on the photo's pixels


@dataclass
class _Grids:
    """The photo's pixels and the coarser ones of the correction image, which span the same
    field of view: area means down (``down``), bilinear up (``to_photo``), the ratio's
    radial profile (``profile``) and ring quotients (``rings``).

    A pixel of the correction image holds the area means of M and S over the photo's
    pixels it covers, so the ratio's radial profile is evaluated at the photo's pixels' own
    distances, and what a coarse pixel holds of it is its area mean weighted by the photo's
    own S (``profile``)."""

    shape: tuple[int, int]  # the photo's (H, W)
    small_shape: tuple[int, int]  # the correction's (h, w)
    down: object  # scipy.sparse (h·w, H·W): the area means of the photo's pixels over the correction's
    centre_small: tuple[float, float]  # the bulb's image, in the correction's pixels (row, column)
    photo_distance: np.ndarray  # (P,) the photo's pixels' distances from it, in the correction's pixels
    photo_single: np.ndarray  # (C, P) the model's single-scattered glow S on the photo's pixels
    single: np.ndarray  # (h, w, C) its area means on the correction's

    @staticmethod
    def between(shape: tuple[int, int], small: tuple[int, int], centre: tuple[float, float],
                single: np.ndarray) -> "_Grids":
        """``shape`` the photo's, ``small`` the correction's, ``centre`` the bulb's image on
        the photo (row, column, pixels), ``single`` (C, P) the model's S on the photo."""
        from scipy import sparse

        rows, cols = _area_weights(shape[0], small[0]), _area_weights(shape[1], small[1])
        down = sparse.kron(sparse.csr_matrix(rows), sparse.csr_matrix(cols), format="csr")
        scale = (shape[0] / small[0], shape[1] / small[1])  # photo pixels per correction pixel
        centre_small = (centre[0] / scale[0], centre[1] / scale[1])
        rr, cc = np.mgrid[0:shape[0], 0:shape[1]]
        dist = np.hypot((rr + 0.5 - centre[0]) / scale[0], (cc + 0.5 - centre[1]) / scale[1])
        single = np.asarray(single, float)
        s_small = np.asarray(down @ single.T).reshape(tuple(small) + (len(single),))
        return _Grids(tuple(shape), tuple(small), down, centre_small, dist.ravel(), single, s_small)

    def to_photo(self, img: np.ndarray) -> np.ndarray:
        """(h, w, C) on the correction image → (C, P) on the photo's pixels, bilinear."""
        return _to_image(img, self.shape)

    def profile(self, ratio: np.ndarray, ok: np.ndarray) -> _Profile:
        """The radial profile of the ratio (h, w, C) on the correction's pixels: its means over
        rings one pixel wide about the bulb's image (the ``ok`` pixels), linear in the distance
        between the rings' mean distances, extrapolated to the centre (``_to_centre``) and held
        beyond the last ring; 0 in a channel without such a ring.

        On the photo's pixels it is evaluated at their own distances. On a coarser correction's
        pixels it is what they hold of it: the area mean of r·S over S's, with the photo's own
        S. (Correcting the rings' values for that averaging, a deconvolution, kept the noiseless
        convex excess of tests/test_multiple.py within 1 % from 3 pixels out to the tank's
        outline at 4× (48 photo pixels, 12 of the correction) with three steps, against 2.8 %
        without, but it amplified the noise: the ratio's variance per pixel rose by 11 % with
        one step and 22 % with three on the stand-in at 2×, and fits of a 256-pixel espresso
        photo from the truth's own 128-pixel correction (256 paths per pixel, 2 seeds) came out
        σs −6…−21 % with three steps against −5…−9 % without. So the ring means are used as
        they are.)"""
        h, w, n_ch = ratio.shape
        small, photo = np.zeros(ratio.shape), np.zeros_like(self.photo_single)
        dist = _distance((h, w), self.centre_small)
        for c in range(n_ch):
            table = self._ring_table(ratio[..., c], np.ones((h, w)), ok[..., c])
            if table is None:
                continue
            at, values = _to_centre(*table)
            photo[c] = np.interp(self.photo_distance, at, values)
            if self.coarser:
                s_bar = self.single[..., c]
                averaged = (self.down @ (self.photo_single[c] * photo[c])).reshape(h, w)
                small[..., c] = averaged / np.where(s_bar > 0, s_bar, 1.0)
            else:
                small[..., c] = np.interp(dist, at, values)
        return _Profile(small, photo)

    @property
    def coarser(self) -> bool:
        return tuple(self.small_shape) != tuple(self.shape)

    def rings(self, num: np.ndarray, den: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """(C, P) Σ num / Σ den over rings one correction pixel wide about the bulb's image
        (the ``ok`` pixels; rings whose Σ den is 0 skipped), linear in the distance between
        the rings' mean distances, the ends held, at the photo's pixels; 0 in a channel
        without such a ring."""
        out = np.zeros((num.shape[-1], self.photo_distance.size))
        for c in range(num.shape[-1]):
            table = self._ring_table(num[..., c], den[..., c], ok[..., c])
            if table is not None:
                out[c] = np.interp(self.photo_distance, *table)
        return out

    def _ring_table(self, num: np.ndarray, den: np.ndarray, ok: np.ndarray):
        """(rings' mean distances, Σ num / Σ den) over rings one correction pixel wide about
        the bulb's image, of the ``ok`` pixels (h, w), rings whose Σ den is 0 skipped; None
        without such a ring."""
        dist = _distance(num.shape, self.centre_small)
        ring = np.floor(dist).astype(int)[ok]
        n = np.bincount(ring, minlength=1)
        d_sum = np.bincount(ring, weights=den[ok], minlength=len(n))
        seen = (n > 0) & (d_sum > 0)
        if not seen.any():
            return None
        at = np.bincount(ring, weights=dist[ok], minlength=len(n))[seen] / n[seen]
        return at, np.bincount(ring, weights=num[ok], minlength=len(n))[seen] / d_sum[seen]


def _to_centre(at: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nodes of a radial profile with one more at the centre, extrapolated linearly
    from the first two (at least 0), where the innermost ring's mean distance is not 0: the
    photo's pixels inside it, which a coarser correction has, would otherwise be held at
    the innermost ring's value."""
    if len(at) < 2 or at[0] <= 0:
        return at, values
    slope = (values[1] - values[0]) / (at[1] - at[0])
    return np.concatenate([[0.0], at]), np.concatenate([[max(values[0] - slope * at[0], 0.0)], values])


def _area_weights(n_big: int, n_small: int) -> np.ndarray:
    """(n_small, n_big): the share of each small pixel that each big-grid pixel covers (the
    two spanning the same length; rows sum to 1)."""
    edges_big = np.arange(n_big + 1) / n_big
    edges_small = np.arange(n_small + 1) / n_small
    lo = np.maximum(edges_small[:-1, None], edges_big[None, :-1])
    hi = np.minimum(edges_small[1:, None], edges_big[None, 1:])
    return np.clip(hi - lo, 0.0, None) * n_small


def _nearest_inside(ok: np.ndarray) -> np.ndarray:
    """(2, h, w, C) the row and column of the nearest ``ok`` pixel of every pixel, per channel."""
    from scipy.ndimage import distance_transform_edt

    idx = np.zeros((2,) + ok.shape, int)
    for c in range(ok.shape[-1]):
        if ok[..., c].any():
            idx[:, :, :, c] = distance_transform_edt(~ok[..., c], return_distances=False, return_indices=True)
    return idx


def _filled(img: np.ndarray, nearest: np.ndarray) -> np.ndarray:
    """(h, w, C) with every pixel replaced by its nearest ``ok`` pixel's (``_nearest_inside``)."""
    chan = np.broadcast_to(np.arange(img.shape[-1]), img.shape)
    return img[nearest[0], nearest[1], chan]


def _ring_means(values: np.ndarray, rings: np.ndarray, use: np.ndarray) -> np.ndarray:
    """(C, P) every ``use`` pixel's value replaced by the mean over the ``use`` pixels of its
    ring (``rings`` (P,), ring indices), 0 elsewhere."""
    out = np.zeros_like(values, dtype=float)
    for c in range(values.shape[0]):
        ring = rings[use[c]]
        n = np.bincount(ring, minlength=rings.max() + 1)
        total = np.bincount(ring, weights=values[c][use[c]], minlength=len(n))
        out[c][use[c]] = (total / np.maximum(n, 1))[ring]
    return out


def _symmetries(scene: Scene, single: np.ndarray) -> list:
    """The pixel maps of the setup's mirror symmetries (``model.scene.image_symmetries``)
    under which the model's own single-scattered glow (h, w, C) is invariant too (within
    1e-4 of its peak: a check of the maps on an image that has no noise)."""
    h, w = single.shape[:2]
    flat = single.reshape(h * w, -1)
    top = max(float(np.max(np.abs(flat))), 1e-300)
    return [m for m in image_symmetries(scene) if np.max(np.abs(flat[m] - flat)) <= 1e-4 * top]


def _symmetrised(image: np.ndarray, maps: list) -> np.ndarray:
    """(h, w, ...) averaged over its images under the pixel maps."""
    h, w = image.shape[:2]
    flat = image.reshape((h * w,) + image.shape[2:])
    return np.mean([flat[m] for m in maps], axis=0).reshape(image.shape)


def pool_corrections(corrections: list) -> MsCorrection:
    """One correction from several rendered with different seeds at nearby estimates, each
    batch of the same paths per pixel: every batch's ratio carried to the latest estimate
    by its own correction's slopes (``MsCorrection.growth``), the ratio the mean of all
    batches, the slopes their mean weighted by batches, the Monte Carlo noise that of all
    of them."""
    if len(corrections) == 1:
        return corrections[0]
    latest = corrections[-1]
    q_latest = _q_of(latest.at)
    batch_ratio = np.concatenate([c.batch_ratio * c.growth(q_latest)[None] for c in corrections])
    n = np.array([len(c.batch_ratio) for c in corrections], float)
    slopes = np.sum([k * c.slopes for k, c in zip(n, corrections)], axis=0) / n.sum()
    tally_slopes = (np.sum([k * c.tally_slopes for k, c in zip(n, corrections)], axis=0) / n.sum()
                    if all(c.tally_slopes is not None for c in corrections) else None)
    return MsCorrection(at=latest.at, ratio=np.mean(batch_ratio, axis=0), batch_ratio=batch_ratio, slopes=slopes,
                        share=np.sum([k * c.share for k, c in zip(n, corrections)], axis=0) / n.sum(),
                        seconds=sum(c.seconds for c in corrections), single_glow=latest.single_glow,
                        symmetries=min(c.symmetries for c in corrections), tally_slopes=tally_slopes,
                        image_shape=latest.image_shape, rings=latest.rings)


def _q_of(at: np.ndarray) -> np.ndarray:
    """q (C, 5) with the σs, σt, g of ``at`` (C, 3) (log L, κ = 0: ``growth`` uses neither)."""
    sigma_s, sigma_t, g = at[:, 0], at[:, 1], at[:, 2]
    return np.stack([sigma_t - sigma_s, sigma_s, np.arctanh(g), 0 * g, 0 * g], axis=-1)


def _to_image(c_small: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(h, w, C) on the correction image → (C, P) on the photo's pixels (bilinear; the two
    images span the same field of view)."""
    from skimage.transform import resize

    h, w = shape
    up = resize(c_small, (h, w, c_small.shape[-1]), order=1, mode="edge", anti_aliasing=False)
    return np.moveaxis(up, -1, 0).reshape(c_small.shape[-1], -1)


def corrected_problem(problem: FitProblem, correction: MsCorrection, weigh_noise: bool = True,
                      kappa_std: float | None = None, absorption_floor: float | None = None) -> FitProblem:
    """The problem whose glow carries the correction's excess; with ``weigh_noise``, the
    pixels weighted by the correction's Monte Carlo noise too (``MsCorrection.model_variance``);
    ``kappa_std`` the prior std of κ (None: the problem's own, κ free); ``absorption_floor``
    σa ≥ 0 imposed (``FitProblem.absorption_floor``; None: the problem's own)."""
    var_model = correction.model_variance if weigh_noise else None
    kappa = problem.kappa_std if kappa_std is None else kappa_std
    floor = problem.absorption_floor if absorption_floor is None else absorption_floor
    return dataclasses.replace(problem, ms_terms=correction.terms, kappa_std=kappa, var_model=var_model,
                               absorption_floor=floor)


def _physical(q: np.ndarray) -> np.ndarray:
    """(C, 3) σs, σt, g of q."""
    return np.stack([q[:, 1], q[:, 0] + q[:, 1], np.tanh(q[:, 2])], axis=-1)


def moved_by(q_new: np.ndarray, q_old: np.ndarray, cov: np.ndarray) -> float:
    """The largest change of σs, σt or g between two estimates, in standard deviations."""
    return float(np.max(np.abs(_physical(q_new) - _physical(q_old)) / np.maximum(physical_std(cov, q_new), 1e-150)))


# Converged, the iteration stops once the map's Monte Carlo std is below this share of σs's and σt's.
MC_STOP_SHARE = 0.5


def move_threshold(n: int, level: float = 0.05) -> float:
    """z such that n independent standard normal moves all lie within ±z with probability
    1 − ``level`` (Šidák): the test of a move against its Monte Carlo noise is family-wise
    over all channels and parameters (n = 9 for RGB: 2.77; twice the noise for each of
    nine passes an iteration at its fixed point only 66 % of the time)."""
    from scipy.special import ndtri

    return float(ndtri(1.0 - 0.5 * (1.0 - (1.0 - level) ** (1.0 / n))))


def _pooled_with(rendered: list, at: np.ndarray, cov: np.ndarray | None, within: float) -> list:
    """The indices of the corrections in ``rendered`` ((estimate, correction) pairs) rendered
    within ``within`` std (σs, σt, g; ``cov`` the latest fit's) of ``at``: those pooled with
    the next one (none before the first fit, or with ``within`` 0)."""
    if cov is None or within <= 0:
        return []
    return [i for i, (q_c, _) in enumerate(rendered) if moved_by(q_c, at, cov) <= within]


def _batches_in(rendered: list, pool: list) -> int:
    """The batches of the corrections ``pool`` (indices into ``rendered``) together."""
    return sum(len(rendered[i][1].batch_ratio) for i in pool)


def _move_noise_factor(rendered: list, pool: list, pool_prev: list) -> float:
    """Var(ē_new − ē_old) / Var(ē_new) of two pooled maps, each the mean of its corrections'
    batches (of equal paths): σ²(1/k_old + 1/k_new − 2m/(k_old k_new)) over σ²/k_new, with
    k batches in each and m in both; for pools that nest (m = k_old), k_new/k_old − 1."""
    k_new, k_old = _batches_in(rendered, pool), _batches_in(rendered, pool_prev)
    shared = _batches_in(rendered, set(pool) & set(pool_prev))
    return k_new / k_old + 1.0 - 2.0 * shared / k_old


def _start(q: np.ndarray) -> np.ndarray:
    """q (C, 5) of an estimate to start the next fit from (``fit_least_squares``'s ``q0``):
    its σa (of either sign), σs, g and L, with κ = 0 (the corrected fits hold κ there)."""
    q = np.array(q, float)
    q[:, 4] = 0.0
    return q


def _linear_response(problem: FitProblem, lsq: LsqResult, correction: MsCorrection):
    """How the corrected fit's optimum moves when its map changes: a function of the change
    of the ratio δr (C, P) → δq (C, 5), one Gauss–Newton step from the converged fit.

    The model is T·reference + glow·(1 + r̄·E(q)), E the ratio's growth from where it was
    rendered: a map r̄ + δr changes it by S·E·δr, S = glow / (1 + r̄ E) the single-
    scattered part — no render needed. The residual changes by −w·Δmodel, and
    δq = −H⁻¹ Jᵀ δres with H⁻¹ = (JᵀJ)⁻¹ at the same point and weights (``fit_least_squares``)."""
    q = lsq.q
    path = jnp.asarray(problem.path)
    w = np.asarray(lsq.weights)
    m = jnp.asarray(problem.measurement)
    r = tuple(jnp.asarray(a) for a in problem.reference_terms)
    _, jac = _jacobian_physical(problem.geom, jnp.asarray(q), m, jnp.asarray(w), r, path,
                                jnp.asarray(problem.log_source), jnp.asarray(problem.prior_std))
    jac = np.asarray(jac)[:, :-N_PRIORS]  # (C, P, 5), of the residual (m − model)·w
    glow = lsq.model - np.exp(-(q[:, 0] + q[:, 1])[:, None] * problem.path[None]) * problem.reference
    growth = correction.growth(q)
    per_ratio = glow * growth / (1.0 + correction.ratio * growth)  # S·E

    def shift(delta_ratio: np.ndarray) -> np.ndarray:
        return np.einsum("cij,cpj,cp->ci", lsq.cov_unscaled, jac, w * per_ratio * delta_ratio)

    return shift


def mc_covariance(problem: FitProblem, lsq: LsqResult, correction: MsCorrection) -> np.ndarray:
    """(C, 5, 5) covariance of q due to the correction's Monte Carlo noise (module docstring)."""
    shift = _linear_response(problem, lsq, correction)
    shifts = np.stack([shift(r_b - correction.ratio) for r_b in correction.batch_ratio])  # (B, C, 5)
    b = len(shifts)
    dev = shifts - shifts.mean(axis=0)
    # Each batch has b times the variance of their mean, which the fit used.
    return np.einsum("bci,bcj->cij", dev, dev) / max(b - 1, 1) / b


@eqx.filter_jit
def _noise_term_gradient(geom, q, terms, w2_var_r, path):
    """(C, 5) ∂/∂q Σ_p w² Var(r̄) (S·E)², S = σs L Ĝ the model's single-scattered glow and
    E its excess's growth (``fit.problem.ms_growth``): the χ² that the map's noise adds."""
    def one(q_c, terms_c, w2v_c):
        def added(q_):
            single = predict_q(geom, q_, jnp.zeros_like(path), path)  # σs L Ĝ: no bulb light
            return jnp.sum(w2v_c * (single * ms_growth(q_, terms_c)) ** 2)

        return jax.grad(added)(q_c)

    return jax.lax.map(lambda a: one(*a), (q, terms, w2_var_r))


def map_noise_bias(problem: FitProblem, lsq: LsqResult, correction: MsCorrection) -> np.ndarray:
    """(C, 5) the bias of a corrected fit that the map's Monte Carlo noise causes, to second
    order: δq = −(JᵀJ)⁻¹ ½ ∂/∂q Σ_p w² Var(r̄) (S·E)², at the fit's optimum and weights.

    Errors in variables: the model S·(1 + r̄·E(q)) carries a noisy map r̄ = r + ε, and the
    expected χ² of a fit against it is the noiseless χ² plus Σ w² (S·E)² Var(ε), which grows
    with σs (as σs^(2 + 2 a_k), a_k the excess's slope): least squares shrinks the noise term
    by lowering σs, by an amount ∝ Var(ε) ∝ 1/N with the N batches of the map. Measured on a
    camera-simulated photograph of lowfat milk at 8.39 ml in 23 l (`dilumen plan`'s
    recommendation, seed 41, 64×64, multiple scattering 38-70 %), fitted from maps at the
    truth of N batches of 256 paths per pixel (disjoint subsets of 48): σs of R/G/B
    −4.9/−4.1/−1.6 % at N = 6 (8 maps), −2.3/−2.7/−0.9 % at 12, −1.6/−2.0/−0.6 % at 24,
    −0.0/−1.5/−0.5 % at 48, b/N with b ≈ −31/−17/−8 % × batch about an offset (the
    photograph's own noise) of +0.3/−1.3/−0.3 %. This term accounts for −4.0/−1.9/−1.3 % at 6,
    −1.6/−1.0/−0.7 % at 12 (−24/−12/−8.5 % × batch: 65-100 % of it), without noise of its own:
    σs less it −1.1/−2.3/−0.3 % at 6, −0.7/−1.8/−0.2 % at 12, −0.9/−1.5/−0.3 % at 24 and
    +0.4/−1.2/−0.3 % at 48, its spread over maps 1.4/1.9/0.4 % at 6 (1.7/2.1/0.4 % before)
    and 0.5/0.8/0.3 % at 12 (0.6/0.9/0.3 %); σt −2.1/−2.1/−1.0 → −1.0/−1.4/−0.3 % at 12. The
    rest, R's and G's, is the pixels' weights from the fit's own residuals, which the map's
    noise reaches too (``jackknife_bias``, reported). On the stand-in of tests/test_multiple.py
    (a white-noise map of 2 batches, 32×32) it predicts 80 % of a −19 % pull, 36 % of a −57 %
    one: a second-order term, for pulls of a few per cent.
    Part of the iteration's approach from below, which the tallies' gain (~0) did not explain,
    was this bias falling as the pool grew (R −5.7, −4.4, −3.0, −2.7, −2.0 % at 8, 24, 40, 56,
    72 batches); with it subtracted, R still plateaus low there (module docstring)."""
    w2_var_r = np.asarray(lsq.weights) ** 2 * np.where(correction.single_glow > 0, correction.ratio_variance, 0.0)
    grad = np.asarray(_noise_term_gradient(problem.geom, jnp.asarray(lsq.q), jnp.asarray(problem.ms_terms),
                                           jnp.asarray(w2_var_r), jnp.asarray(problem.path)))
    return -np.einsum("cij,cj->ci", lsq.cov_unscaled, 0.5 * grad)


def jackknife_refits(correction: MsCorrection, refit: Callable[[MsCorrection], LsqResult],
                     groups: int = 4) -> np.ndarray | None:
    """(K, C, 5) q of the corrected fit repeated without each of ``groups`` groups of the
    map's batches (dealt in turn, so that every correction of a pooled map is in every
    group; ``refit``: map → fit), for ``jackknife_inflation`` and ``jackknife_bias``; None
    with fewer than two batches per group."""
    b = len(correction.batch_ratio)
    if b < 2 * groups:
        return None
    estimates = []
    for k in range(groups):
        keep = np.arange(b) % groups != k
        sub = dataclasses.replace(correction, batch_ratio=correction.batch_ratio[keep],
                                  ratio=correction.batch_ratio[keep].mean(axis=0))
        estimates.append(refit(sub).q)
    return np.stack(estimates)


def jackknife_inflation(lsq: LsqResult, cov_mc: np.ndarray, refits: np.ndarray | None) -> np.ndarray:
    """(C,) the factor by which the variance of σs, σt and g due to the map's Monte Carlo
    noise exceeds ``cov_mc`` (the linear response, ``mc_covariance``), by the delete-a-group
    jackknife of the whole corrected fit: the batches dealt into K groups, the fit repeated
    with the map of the batches outside each group (``refits``, as ``jackknife_refits``
    returns them; None: 1), v = (K − 1)/K Σ_k (q₋ₖ − q̄)² (Efron & Tibshirani 1993,
    §11.5); per channel the mean of v / cov_mc over the three, at least 1 (K refits: with
    K = 4, three degrees of freedom per parameter, so a noisy factor, but no longer a blind one).

    Why: the linear response sees one Gauss–Newton step with the weights held, but the fit
    also re-weighs its pixels by the map's spread (and, where multiple scattering dominates,
    by its own residuals), and the map's ring profile is a ratio of noisy sums. At lowfat
    milk's truth four independent maps of 16 batches scattered σs by 2.2/1.7/0.6 % against a
    linear-response std of 1.5/0.8/0.5 %; the halves of each map, fitted apart, gave
    2.1/1.3/0.7 % (rms of half their difference)."""
    if refits is None:
        return np.ones(len(lsq.q))
    est = np.stack([_physical(q) for q in refits])  # (K, C, 3)
    k = len(est)
    v = (k - 1) / k * np.sum((est - est.mean(axis=0)) ** 2, axis=0)
    linear = physical_std(cov_mc, lsq.q) ** 2
    ratio = np.where(linear > 0, v / np.where(linear > 0, linear, 1.0), 1.0)
    return np.maximum(np.mean(ratio, axis=-1), 1.0)


def jackknife_bias(q: np.ndarray, refits: np.ndarray) -> np.ndarray:
    """(C, 5) the bias of the corrected fit q that the map's finite paths leave, by the
    delete-a-group jackknife: (K − 1)(q̄₋ₖ − q), q₋ₖ the fits without each of K groups of
    the map's batches (``jackknife_refits``; Quenouille 1956, Efron & Tibshirani 1993,
    §10.5). A bias b/N, N the map's batches, is b/(N − N/K) in each refit, so this is b/N:
    removed to first order, at the price of noise (K − 1 degrees of freedom).

    Where the fits are taken less ``map_noise_bias`` (``MsSettings.debias``), this is what is
    left of the pull: the part through the pixels' weights from each fit's own residuals.
    It is reported, not subtracted (``MsSettings.jackknife_debias``), because it is noisy:
    on the 8.39 ml lowfat photograph of ``map_noise_bias`` (maps at the truth), σs of R/G/B
    less both came out +0.1/−1.0/−0.2 % at N = 8 (6 maps; less the pull alone −0.6/−1.8/−0.2 %),
    +0.2/−1.5/−0.2 % at 12 (−0.7/−1.8/−0.2 %), but spread over the maps by 2.9/1.2/0.4 % and
    2.4/1.1/0.3 % against 1.0/1.1/0.4 % and 0.5/0.8/0.3 %, and at N = 48 it moved R by +2.7 %
    (σt +3.6 %)."""
    k = len(refits)
    return (k - 1) * (np.mean(refits, axis=0) - q)


def _inflated(cov: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """(C, 5, 5) ``cov`` with channel c's scaled by ``factor[c]``."""
    return cov * np.asarray(factor)[:, None, None]


def fixed_point_gain(problem: FitProblem, lsq: LsqResult, correction: MsCorrection) -> np.ndarray | None:
    """(C, 5, 5) G = ∂F/∂q₀: how the corrected fit F moves when the estimate q₀ its map
    was rendered at moves, from the derivative tallies (None without them).

    The map r(q₀) changes with q₀ as its tallies say, ∂ log r = a_k ∂ log σs₀ − a_L ∂σt₀ +
    a_g ∂g₀ (``render_correction``'s ``tally_slopes``); the model already follows the part
    its own slopes give (``slopes``: a_k = 1, a_L = a_g = 0 by default), and G carries the
    rest through the fit's linear response (``_linear_response``). The iteration's estimate
    is the fixed point q̂ = F(q̂; data, map noise), so a disturbance ε of F moves it by
    (I − G)⁻¹ ε: where G is near 1 the iteration is neutral (regular milk, σs), and the
    standard deviations of F alone understate the estimate's."""
    if correction.tally_slopes is None:
        return None
    shift = _linear_response(problem, lsq, correction)
    da = correction.tally_slopes - correction.slopes  # (C, 3, P): a_k, a_L, a_g
    sigma_s0, g0 = correction.at[:, 0], correction.at[:, 2]
    d_log_ratio = [-da[:, 1],  # σa₀ (σt₀ with it)
                   da[:, 0] / sigma_s0[:, None] - da[:, 1],  # σs₀ (σt₀ with it)
                   da[:, 2] * (1.0 - g0**2)[:, None],  # atanh g₀
                   np.zeros_like(da[:, 0]), np.zeros_like(da[:, 0])]  # log L, κ: the map has neither
    return np.stack([shift(correction.ratio * d) for d in d_log_ratio], axis=-1)  # (C, 5 moved, 5 moving)


def through_fixed_point(cov: np.ndarray, gain: np.ndarray | None) -> np.ndarray:
    """(C, 5, 5) the covariance of the fixed point, (I − G)⁻¹ cov (I − G)⁻ᵀ, from that of F."""
    if gain is None:
        return cov
    a = np.linalg.pinv(np.eye(gain.shape[-1])[None] - gain)
    return np.einsum("cij,cjk,clk->cil", a, cov, a)


def _sqrtm(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The symmetric square root of a covariance (n, n) and its pseudo-inverse."""
    val, vec = np.linalg.eigh(0.5 * (cov + cov.T))
    keep = val > max(val.max(), 0.0) * 1e-14
    root = np.where(keep, np.sqrt(np.where(keep, val, 0.0)), 0.0)
    inv = np.where(keep, 1.0 / np.where(keep, root, 1.0), 0.0)
    return (vec * root) @ vec.T, (vec * inv) @ vec.T


def widen_draws(draws: dict, channels, cov_from: np.ndarray, cov_to: np.ndarray,
                shift: np.ndarray | None = None) -> dict:
    """Posterior draws of the last corrected fit (per channel (N, 5) of q), its map held
    fixed, carried to the fixed point's covariance: q ↦ q̄ + A (q − q̄), A = S_to S_from⁻¹ with
    S the symmetric square roots of ``cov_from`` (the fit's own, ``MsFit.cov_one_fit``) and
    ``cov_to`` (``MsFit.lsq.cov``: with the correction's Monte Carlo noise and gain), so that
    draws whose covariance is ``cov_from`` get ``cov_to`` and keep their shape otherwise
    (the correction's part is Gaussian to first order); with ``shift`` (C, 5), moved by it
    too (``MsFit.mc_bias`` subtracted: the draws sample the fit's own optimum's posterior)."""
    out = dict(draws)
    for c, ch in enumerate(channels):
        d = np.asarray(draws[ch], float)
        _, inv_from = _sqrtm(cov_from[c])
        root_to, _ = _sqrtm(cov_to[c])
        mean = d.mean(axis=0)
        out[ch] = mean + (0.0 if shift is None else shift[c]) + (d - mean) @ (root_to @ inv_from).T
    return out


def _coords(q: np.ndarray, std: np.ndarray) -> np.ndarray:
    """(C, 3) the coordinates the iteration moves in: asinh(σs / s_s), asinh(σt / s_t) and
    atanh g, with ``std`` (C, 2) the stds s_s, s_t of σs and σt at the first corrected fit.

    Where σ ≫ s this is log σ (up to a constant, which Anderson mixing ignores): the
    correction scales the glow, and σs, σt move by factors. Where σt is not told apart from 0
    (a faint photograph: lowfat milk at 0.1 ml in 23 l, σt 1e-8 ± 2e-5 /mm, σa < 0 unconstrained),
    it is linear in σt: in log σt a σt within its std of 0 lies ever so many units from one a
    std away, so that a mixing step of a fraction of a std could move it by decades (and σt ≤ 0
    has no log). The non-convergence seen there came from the start (``_start``): with these
    coordinates and the old start it was unchanged."""
    return np.concatenate([np.arcsinh(_physical(q)[:, :2] / std), q[:, 2:3]], axis=-1)


def _from_coords(x: np.ndarray, like: np.ndarray, std: np.ndarray) -> np.ndarray:
    """q (C, 5) with σs, σt, atanh g from x (``_coords``) and log L, κ from ``like``."""
    # σs, σt > 0 (the solver's coordinates are their logs): a step below 0 stops just above it
    sigma_s, sigma_t = (np.maximum(std[:, k] * np.sinh(x[:, k]), 1e-6 * std[:, k]) for k in (0, 1))
    return np.stack([sigma_t - sigma_s, sigma_s, x[:, 2], like[:, 3], like[:, 4]], axis=-1)


def anderson_step(xs: list, fs: list, depth: int = 3) -> np.ndarray:
    """The next point of the fixed-point iteration x = F(x) by Anderson mixing (Anderson
    1965; Walker & Ni 2011), per channel, from the points ``xs`` (each (C, n)) and their
    images ``fs`` = F(xs): the combination of the last ``depth`` + 1 images whose residuals
    F(x) − x cancel best. A plain iteration oscillates when the correction over-reacts to the
    estimate (at 100 % multiple scattering its rate is near −1); this removes it."""
    x, f = np.asarray(xs[-1]), np.asarray(fs[-1])
    g = f - x
    m = min(depth, len(xs) - 1)
    if m == 0:
        return f
    out = np.empty_like(f)
    for c in range(f.shape[0]):
        dg = np.stack([(fs[-i][c] - xs[-i][c]) - (fs[-i - 1][c] - xs[-i - 1][c]) for i in range(1, m + 1)], axis=-1)
        df = np.stack([fs[-i][c] - fs[-i - 1][c] for i in range(1, m + 1)], axis=-1)
        gamma, *_ = np.linalg.lstsq(dg, g[c], rcond=1e-8)
        out[c] = f[c] - df @ gamma
    return out


SIMILARITY_ALBEDO = 0.999  # the start's albedo where multiple scattering dominates (milk: > 0.9995)


def similarity_start(q: np.ndarray, channels: np.ndarray) -> np.ndarray:
    """The start of the iteration for channels where multiple scattering dominates (C, 5).

    There the single-scattering fit misplaces σs and g (40-50 % and up to 0.14 low on
    lowfat milk) but keeps what the photo shows robustly: σt, from the bulb's attenuation,
    and the reduced scattering coefficient σs(1 − g), which sets the far glow once light
    has scattered several times (the similarity relation; van de Hulst 1980, Wyman et al.
    1989) — within 0.1-4.8 % on lowfat milk. The start keeps both, with a high albedo
    (``SIMILARITY_ALBEDO``: what makes multiple scattering dominate at these amounts), and
    lets the iteration move σa freely; other channels keep q."""
    sigma_t = np.maximum(q[:, 0] + q[:, 1], 1e-12)
    reduced = q[:, 1] * (1.0 - np.tanh(q[:, 2]))
    sigma_s = SIMILARITY_ALBEDO * sigma_t
    g = np.clip(1.0 - reduced / sigma_s, -0.9, 0.995)
    new = np.stack([sigma_t - sigma_s, sigma_s, np.arctanh(g), q[:, 3], np.zeros(len(q))], axis=-1)
    return np.where(np.asarray(channels, bool)[:, None], new, np.asarray(q, float))


UNPHYSICAL_STD = 3.0  # σa this many std below 0 (and below −10 % of σs): no medium absorbs negatively


def unphysical_channels(single: LsqResult) -> np.ndarray:
    """(C,) bool: channels whose single-scattering estimate has σa below 0 by more than
    ``UNPHYSICAL_STD`` of its std and by more than a tenth of σs — a minimum of the wrong
    model rather than a noisy σa ≈ 0 (lowfat milk's R channel at 16 ml: σa = −2.1 σt, g −0.88,
    which ``similarity_start`` then carried on: σs −50 %, σt −37 %)."""
    q = single.q
    std_a = np.sqrt(np.maximum(single.cov[:, 0, 0], 0.0))
    return (q[:, 0] < -UNPHYSICAL_STD * std_a) & (q[:, 0] < -0.1 * q[:, 1])


def borrowed_sigma_t(problem: FitProblem, dominant: bool) -> np.ndarray:
    """σt (C,) for ``borrowed_start``: the bulb's attenuation (``fit.lsq.bulb_attenuation``);
    without it, NaN (the neighbour's σt) where multiple scattering dominates (``dominant``:
    the fit holds σa ≥ 0), else ``fit.lsq.initial_guess``'s (comments in
    ``fit_with_ms_correction``)."""
    sigma_t = bulb_attenuation(problem)
    if dominant or np.all(np.isfinite(sigma_t)):
        return sigma_t
    return np.where(np.isfinite(sigma_t), sigma_t, np.exp(initial_guess(problem)[:, 0]))


def borrowed_start(q: np.ndarray, bad: np.ndarray, sigma_t: np.ndarray | None = None) -> np.ndarray:
    """The start (C, 5) of channels ``bad``: their own σt (``sigma_t``, the bulb's
    attenuation, ``fit.lsq.bulb_attenuation``) or, where that is None or NaN, the nearest
    good channel's σt, with the albedo and g of that channel (one material's σt, albedo and
    g change slowly across the colour channels — lowfat milk's σt by 15 % from R to G —; a
    start only, the fit moves them freely); the other channels keep q."""
    bad = np.asarray(bad, bool)
    good = np.flatnonzero(~bad)
    out = np.array(q, float)
    if not good.size:
        return out
    own = np.full(len(q), np.nan) if sigma_t is None else np.asarray(sigma_t, float)
    for c in np.flatnonzero(bad):
        k = good[np.argmin(np.abs(good - c))]
        total = q[k, 0] + q[k, 1]
        albedo = q[k, 1] / max(total, 1e-300)
        st = own[c] if np.isfinite(own[c]) else total
        out[c] = [st * (1.0 - albedo), st * albedo, q[k, 2], q[c, 3], 0.0]
    return out


def fit_with_ms_correction(problem: FitProblem, render: RenderAllOrders, settings: MsSettings = MsSettings(),
                           single: LsqResult | None = None,
                           progress: Callable[[str], None] | None = None) -> MsFit:
    """Fit with the glow corrected for multiple scattering, iterated to a fixed point.

    The first correction is rendered at the single-scattering estimate, or, where a quick
    look finds multiple scattering above ``settings.similarity_above``, at
    ``similarity_start`` of it (module docstring). The fit takes ``dominant_settings``
    where the quick look, or the share of a correction rendered with the derivative
    tallies, exceeds ``settings.dominant_above`` (that correction is then rendered again).

    The estimate q at which a correction is rendered and the corrected fit F(q) that it
    gives agree at the fixed point: the iteration stops when σs, σt and g of F(q) lie
    within ``settings.tol`` standard deviations of q's (the fit's and the correction's
    Monte Carlo noise together); it has converged too when, the map pooling earlier
    corrections, every move lies within the noise by which the pooled map changed (family-wise at 5 %),
    and then stops once the map's noise is below ``MC_STOP_SHARE`` of σs's and σt's std (module
    docstring). The next
    q is F(q), or with ``settings.mixing`` F(q) mixed with the earlier iterates
    (``anderson_step``) in log σs, log σt and atanh g, in units of the fit's standard
    deviations.

    Parameters
    ----------
    problem : the single-scattering problem (fit.problem.build_problem)
    render : renders the glow with all orders and its single-scattering part (``RenderAllOrders``)
    settings : MsSettings
    single : the single-scattering fit to start from (fitted here when None)
    progress : called with a one-line status before every Monte Carlo correction

    Returns
    -------
    MsFit, whose ``lsq.cov`` includes the correction's Monte Carlo noise (``mc_std``).
    """
    start = time.perf_counter()
    single = fit_least_squares(problem) if single is None else single
    at = single.q  # where the next correction is rendered
    history, moved, xs, fs = [single.q], [], [], []
    similarity = np.zeros(len(at), bool)
    if settings.similarity_above is not None or settings.dominant_above is not None:
        # A quick look (16 paths per pixel, 48 pixels across, like `dilumen fit`'s check):
        # where multiple scattering dominates, start where the similarity relation says
        # (from the single-scattering start lowfat milk's B channel walked to a second
        # fixed point, σt −88 %; from this one it came within 6-8 %), and fit in the regime
        # for it (``dominant_settings``).
        look = dataclasses.replace(settings, spp=16, batches=1, size=48, derivatives=False)
        share = np.nan_to_num(render_correction(problem, at, render, look, seed=settings.seed + 999).share)
    if settings.similarity_above is not None:
        # every channel, once one is there: the channels are one material, and where the
        # single fit underestimates σs the look underestimates the share (lowfat milk R: 99 %
        # at the truth, below 50 % at the single fit's estimate; left there, σt came out 17 % low)
        similarity = np.full(len(at), bool(np.any(share > settings.similarity_above)))
        if similarity.any():
            at = similarity_start(at, similarity)
            history.append(at)
    dominant = settings.dominant_above is not None and bool(np.any(share > settings.dominant_above))
    if dominant:
        settings = dominant_settings(settings)
    # A channel whose single-scattering fit is unphysical (σa well below 0) starts from its
    # neighbours' albedo and g instead: from its own minimum, or the similarity start of it,
    # the iteration stayed there. Its σt is the bulb's attenuation where the bulb has core
    # pixels. Without (a bulb under ~2 pixels across), where multiple scattering dominates
    # and the fit holds σa ≥ 0, the neighbour's: ``initial_guess``'s σt, 1.02 σs of its g
    # scan there, put lowfat milk's R 150 % high at 64×64, and from there the iteration came
    # down by a third a correction (+150, +102, +67, +46, +13 %) and had not settled after
    # five. Elsewhere, σa free, ``initial_guess``'s: from above the iteration leaves the basin
    # of the unphysical minimum (the stand-in of the tests: from 3.7× σt within 1 % in three
    # corrections), from the neighbour's σt (+20 %) it went back into it (σt −16 %, σa < 0).
    borrowed = unphysical_channels(single)
    if borrowed.any() and not borrowed.all():
        at = borrowed_start(at, borrowed, borrowed_sigma_t(problem, dominant))
        history.append(at)
    else:
        borrowed = np.zeros(len(at), bool)
    rendered = []  # (estimate it was rendered at, correction) of every iteration

    def corrected_fit(correction: MsCorrection, q_start: np.ndarray) -> tuple[FitProblem, LsqResult, np.ndarray]:
        # The first corrected fit weighs the pixels by its own residuals; the later ones keep
        # those weights, so that the iteration's map moves with the correction only (with
        # weights re-estimated from every fit's residuals it jittered by ~0.5 std).
        # Where multiple scattering dominates, every fit weighs the pixels by its own
        # residuals: kept from an earlier fit (a cheaper map, an estimate further off), the
        # weights left lowfat milk's R wandering along σs ≈ σt (−3.5 → +17 % at the fifth
        # correction, and −1.0 → +19 % with the weights of the first 16-batch fit); with its
        # own, R, G and B came within 0.6 % in σs and σt. (``settings``, ``dominant`` and
        # ``first`` as they are when it is called.)
        corrected = corrected_problem(problem, correction, settings.weigh_noise, settings.kappa_std,
                                      settings.absorption_floor)
        lsq = fit_least_squares(corrected, q0=_start(q_start), weights_of=None if dominant else first)
        pull = map_noise_bias(corrected, lsq, correction)
        if settings.debias:
            # The estimate is the fit's optimum less the pull of the map's noise: the next map
            # is rendered there, the moves are measured from it, the jackknife refits are too.
            lsq = dataclasses.replace(lsq, q=lsq.q - pull)
        return corrected, lsq, pull

    stopped_by = "max_iterations"
    converged_at = None  # the first correction whose move lay below tol or within its Monte Carlo noise
    converged_on = 0  # the batches its pool held
    correction = fixed = lsq = first = None
    scale = cov_total = None
    pool_prev = []
    for it in range(1, settings.max_iterations + 1):
        if progress is not None:
            progress(f"multiple scattering: Monte Carlo correction {it} of at most {settings.max_iterations}")
        # Every correction has its own seeds, and those rendered near the latest estimate
        # are pooled, so that the map's Monte Carlo noise falls as the iteration settles
        # (with the same seeds every time it stayed, and the estimate wandered by 0.5-1.4
        # std). (A first correction of a quarter of the batches, to carry the estimate most
        # of the way cheaply, threw σt 20-35 % off on shampoo and espresso.)
        near = _pooled_with(rendered, at, cov_total, settings.pool_within)
        this = dominant_correction(settings, it) if dominant else settings
        if dominant and converged_at is not None and licenses_completion(converged_on, settings):
            this = completing_pool(this, _batches_in(rendered, near), dominant_pool_of(settings))
        new = render_correction(problem, at, render, this, seed=settings.seed + 1000 * it)
        if (not dominant and settings.dominant_above is not None and new.tally_slopes is not None
                and np.any(np.nan_to_num(new.share) > settings.dominant_above)):
            # The quick look saw the share at the single-scattering estimate, which is low
            # where multiple scattering is strong (espresso at 18.5 ml: below 50 % there, 58-64 %
            # at the truth; fitted on in the σs scaling, σs came out 8-23 % high, ± 7-13 %):
            # the correction's own share decides too, and this correction is rendered again
            # in the regime for it (if the renderer gives the tallies that regime needs).
            dominant = True
            settings = dominant_settings(settings)
            this = dominant_correction(settings, it)
            new = render_correction(problem, at, render, this, seed=settings.seed + 1000 * it + 500)
        rendered.append((at, new))
        pool = near + [len(rendered) - 1]
        correction = pool_corrections([rendered[i][1] for i in pool])
        fixed, lsq, pull = corrected_fit(correction, at)
        first = lsq if first is None else first
        # Moves within the correction's own Monte Carlo noise mean nothing: the test is in
        # units of the whole standard deviation.
        cov_mc = mc_covariance(fixed, lsq, correction)
        inflation_mc = bias_left = None
        if settings.jackknife and len(pool) >= 2:
            # The pooled map's noise reaches the fit beyond its linear response (weights,
            # profile), and pulls it beyond ``map_noise_bias`` (``jackknife_bias``): both
            # measured by refits with groups of its batches left out.
            refits = jackknife_refits(correction, lambda sub, q=lsq.q: corrected_fit(sub, q)[1], settings.jackknife)
            if refits is not None:
                inflation_mc = jackknife_inflation(lsq, cov_mc, refits)
                cov_mc = _inflated(cov_mc, inflation_mc)
                bias_left = jackknife_bias(lsq.q, refits)
                if settings.jackknife_debias:
                    lsq = dataclasses.replace(lsq, q=lsq.q - bias_left)
        cov_total = lsq.cov + cov_mc
        moved.append(moved_by(lsq.q, at, cov_total))
        history.append(lsq.q)
        if moved[-1] < settings.tol:
            stopped_by = "moved_below_tol"
            converged_at = it if converged_at is None else converged_at
            break
        # Once the map pools earlier corrections, a move may be nothing but the Monte Carlo
        # noise by which the new pool's map differs from the old one's: then the fixed point
        # is reached to that noise (which the reported std carries), and the iteration has
        # converged (a gate on the largest move, below one std, had kept espresso and shampoo
        # from it: where the correction's noise is most of the std, the move's noise alone
        # is 0.5-0.8 std, and the largest of nine such moves ~2).
        if len(pool) >= 2 and pool_prev and converged_at is None:
            noise = physical_std(cov_mc * _move_noise_factor(rendered, pool, pool_prev), lsq.q)
            step = np.abs(_physical(lsq.q) - _physical(history[-2]))
            if np.all(step <= move_threshold(step.size) * noise):
                converged_at, converged_on = it, _batches_in(rendered, pool)
        # Converged, it goes on only to average the map's noise down, and stops once that is
        # less than MC_STOP_SHARE of the std of σs and of σt (with a pool of two, shampoo's σs
        # had come out 4 % off, ± 2.3 %, the map's noise 0.8 of it); where multiple scattering
        # dominates, not before the pool holds ``dominant_pool`` batches or the schedule's last
        # correction is rendered (the early, cheap maps only carry the estimate near the answer).
        share_mc = physical_std(cov_mc, lsq.q)[:, :2] / physical_std(cov_total, lsq.q)[:, :2]
        pooled_enough = (not dominant or it >= len(settings.dominant_batches)
                         or 0 < dominant_pool_of(settings) <= _batches_in(rendered, pool))
        if converged_at is not None and pooled_enough and np.all(share_mc <= MC_STOP_SHARE):
            stopped_by = "moves_within_monte_carlo_noise"
            break
        pool_prev = pool
        if scale is None:  # the coordinates (``_coords``) and their stds, fixed for the whole iteration
            s0 = np.maximum(physical_std(lsq.cov, lsq.q)[:, :2], 1e-300)
            # a fit's σs and σt are > 0 (the solver's coordinates are their logs)
            scale = np.concatenate([s0 / np.hypot(_physical(lsq.q)[:, :2], s0), np.sqrt(lsq.cov[:, 2, 2])[:, None]],
                                   axis=-1)
        xs.append(_coords(at, s0) / scale)
        fs.append(_coords(lsq.q, s0) / scale)
        at = _from_coords(anderson_step(xs, fs, settings.mixing) * scale, lsq.q, s0)
    # The estimate is the iteration's fixed point, whose noise is F's through (I − G)⁻¹.
    gain = fixed_point_gain(fixed, lsq, correction)
    cov_fixed_point = through_fixed_point(cov_total, gain)
    inflation = physical_std(cov_fixed_point, lsq.q) / np.maximum(physical_std(cov_total, lsq.q), 1e-300)
    cov_one_fit = lsq.cov
    lsq = dataclasses.replace(lsq, cov=cov_fixed_point,
                              cov_unscaled=through_fixed_point(lsq.cov_unscaled + cov_mc, gain))
    return MsFit(lsq=lsq, problem=fixed, single=single, correction=correction, iterations=len(moved),
                 history=history, moved=moved, mc_cov=through_fixed_point(cov_mc, gain), stopped_by=stopped_by,
                 converged_at=converged_at,
                 pooled=len(pool), seconds=time.perf_counter() - start,
                 derivatives=settings.derivatives, similarity=similarity, borrowed=borrowed, gain=gain,
                 std_inflation=inflation,
                 cov_one_fit=cov_one_fit, dominant=dominant, mc_inflation=inflation_mc,
                 mc_bias=pull, mc_bias_left=bias_left, debiased=settings.debias,
                 jackknife_debiased=bias_left is not None and settings.jackknife_debias)


def correction_summary(fit: MsFit, channels) -> dict:
    """Per channel, what fit.json's diagnostics say of the correction: iterations, whether
    it converged, the Monte Carlo part of the standard deviations, the share multiple
    scattering adds at the estimate, and the single-scattering estimate beside it."""
    out = {}
    if fit.derivatives:  # excess-weighted means of the slopes of log(M/S) (fit.problem.ms_factor)
        corr = fit.correction
        w = corr.single_glow * corr.ratio  # the excess, M
        slopes = np.sum(corr.slopes * w[:, None], axis=-1) / np.maximum(np.sum(w, axis=-1), 1e-300)[:, None]
    std_mc = physical_std(fit.mc_cov, fit.lsq.q)  # σs, σt (with σa and σs's covariance), g
    q0 = fit.single.q
    for c, ch in enumerate(channels):
        out[ch] = {"method": "monte carlo ratio with derivative tallies, iterated" if fit.derivatives
                   else "monte carlo ratio, iterated", "iterations": fit.iterations,
                   "converged": bool(fit.converged), "stopped_by": fit.stopped_by,
                   "converged_at": None if fit.converged_at is None else int(fit.converged_at),
                   "corrections_pooled": int(fit.pooled), "symmetries": int(fit.correction.symmetries),
                   # where the quick look found multiple scattering dominating: tally slopes,
                   # κ = 0, σa ≥ 0 (dominant_settings)
                   "dominant_multiple_scattering": bool(fit.dominant),
                   "image_pixels": (None if fit.correction.image_shape is None  # width, height
                                    else [int(fit.correction.image_shape[1]), int(fit.correction.image_shape[0])]),
                   "moved_std": [float(m) for m in fit.moved],
                   "start": ("neighbouring channel" if fit.borrowed is not None and fit.borrowed[c]
                             else "similarity" if fit.similarity is not None and fit.similarity[c]
                             else "single scattering"),
                   "multiple_scattering_fraction": float(fit.correction.share[c]),
                   "monte_carlo_std": {"sigma_s": float(std_mc[c, 0]), "sigma_t": float(std_mc[c, 1]),
                                       "g": float(std_mc[c, 2])},
                   "single_scattering": {"sigma_s": float(q0[c, 1]), "sigma_t": float(q0[c, 0] + q0[c, 1]),
                                         "g": float(np.tanh(q0[c, 2]))},
                   "seconds": float(fit.seconds)}
        optimum = fit.lsq.q + fit.subtracted
        for key, bias, subtracted in (("monte_carlo_bias", fit.mc_bias, fit.debiased),
                                      ("monte_carlo_bias_jackknife", fit.mc_bias_left, fit.jackknife_debiased)):
            if bias is not None:
                # the pull of the map's noise on the fit (map_noise_bias), and what the jackknife
                # finds left of it (jackknife_bias); "subtracted" from the estimate or not
                b = _physical(optimum) - _physical(optimum - bias)
                out[ch][key] = {"sigma_s": float(b[c, 0]), "sigma_t": float(b[c, 1]), "g": float(b[c, 2]),
                                "subtracted": bool(subtracted)}
        if fit.mc_inflation is not None:
            # by how much the map's noise reaches σs, σt and g beyond the linear response, in variance
            out[ch]["monte_carlo_jackknife_factor"] = float(fit.mc_inflation[c])
        if fit.gain is not None:
            # The largest |eigenvalue| of G: the iteration contracts by it per correction; near or
            # above 1 the fixed point is not pinned by the photograph (fixed_point_gain).
            out[ch]["fixed_point_gain"] = float(np.max(np.abs(np.linalg.eigvals(fit.gain[c]))))
            out[ch]["std_inflation"] = dict(zip(("sigma_s", "sigma_t", "g"), (float(v) for v in fit.std_inflation[c])))
        if fit.derivatives:
            out[ch]["slopes"] = dict(zip(("events_minus_one", "extra_path_mm", "phase_score"),
                                         (float(v) for v in slopes[c])))
    return out
