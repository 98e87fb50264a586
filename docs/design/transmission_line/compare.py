"""Error tables of the modal line model (model.py) against the dissipative model (reference.py).
Errors: e_dB = 20 log10|H_model/H_exact|, e_deg = angle(H_model/H_exact), max over 1..300 Hz
(log grid of NF points + every lossless quarter- and half-wave frequency n c/(4L) in the band)."""
import sys

import numpy as np

sys.path.insert(0, __import__('os').path.dirname(__import__('os').path.abspath(__file__)))
import model as mdl
import reference as ref

NF = 12000
FMAX = 300.0
TOL_DB, TOL_DEG = 1.0, 10.0


def grid(p):
    c = np.sqrt(p['beta'] / p['rho'])
    f = np.logspace(0, np.log10(FMAX), NF)
    extra = [n * c / (4 * p['L']) for n in range(1, 400) if 1 <= n * c / (4 * p['L']) <= FMAX]
    return np.unique(np.r_[f, extra])


def ss_resp(A, B, C, Dm, f):
    """fast frequency response via eigendecomposition (checked against a direct solve below)."""
    lam, V = np.linalg.eig(A)
    Vi = np.linalg.inv(V)
    CB = (C @ V)[None, :, :] / (2j * np.pi * f[:, None, None] - lam[None, None, :])
    H = np.einsum('fon,ni->foi', CB, Vi @ B) + Dm[None]
    return H


def errs(Ha, He):
    r = Ha / He
    return np.max(np.abs(20 * np.log10(np.abs(r)))), np.max(np.abs(np.degrees(np.angle(r))))


def modal_fd(s, p, M, Zfun, x_fit=None, resid=True):
    """Same modal structure evaluated in the frequency domain with an arbitrary per-length
    impedance Zfun(s) in every mode (used with the exact Bessel Z: 'ideal friction')."""
    c = np.sqrt(p['beta'] / p['rho'])
    L = p['L']
    Ar = np.pi * p['D']**2 / 4
    Y = Ar * s / p['beta']
    Z = Zfun(s)
    lam = (np.arange(1, M + 1) - 0.5) * np.pi
    Zin = 0
    G = 0
    for i in range(M):
        den = Z * Y + (lam[i] / L)**2
        Zin = Zin + (2 / L) * Z / den
        G = G + (lam[i] / L) * (2 / L) * (-1)**i / den
    d = 1 - np.sum(2 * (-1.0)**np.arange(M) / lam)
    if resid:
        xm = 2 * np.pi * FMAX * L / c
        tp = mdl.tail_params(M, mdl.default_x_fit(M, xm) if x_fit is None else x_fit)
        den = Z * Y + (tp['lam_r'] / L)**2
        Zin = Zin + tp['eta'] / L * Z / den
        G = G + (tp['lam_r'] / L) * tp['eps'] / L / den
        d = tp['d']
    return Zin, G + d


def exact_poles(p, nmax):
    """poles of the dissipative line (cosh(Gamma L) = 0): Z(s) Y(s) L^2 + lam_k^2 = 0, Newton."""
    c = np.sqrt(p['beta'] / p['rho'])
    Ar = np.pi * p['D']**2 / 4
    out = []
    for k in range(1, nmax + 1):
        lam = (k - 0.5) * np.pi
        F = lambda s: ref.Zser(s, **p) * Ar * s / p['beta'] * p['L']**2 + lam**2
        s = 1j * lam * c / p['L']
        for _ in range(50):
            h = 1e-6 * abs(s)
            ds = -F(s) / ((F(s + h) - F(s - h)) / (2 * h))
            s = s + ds
            if abs(ds) < 1e-12 * abs(s):
                break
        out.append(complex(s))
    return np.array(out)


def case_errors(p, M, **kw):
    A, B, C, Dm, info = mdl.build_ss(p['rho'], p['mu'], p['beta'], p['L'], p['D'], M, f_max=FMAX, **kw)
    f = grid(p)
    H = ss_resp(A, B, C, Dm, f)
    tp = ref.two_port(2j * np.pi * f, **p)
    ez = errs(-H[:, 0, 1], tp['Zin'])
    eg = errs(H[:, 0, 0], tp['Gblk'])
    stable = np.max(np.linalg.eigvals(A).real) < 0
    return ez, eg, info, stable, (A, B, C, Dm, H, f, tp)


def fd(s,p,M,Zlist,tp):
    L=p['L']; Ar=np.pi*p['D']**2/4; Y=Ar*s/p['beta']
    lam=np.r_[(np.arange(1,M+1)-0.5)*np.pi, tp['lam_r']]
    h=np.r_[np.full(M,2.0),tp['eta']]/L; e=np.r_[2.0*(-1.0)**np.arange(M),tp['eps']]/L
    Zin=0;G=tp['d']
    for i in range(M+1):
        Z=Zlist[i](s); kap=lam[i]/L; den=Z*Y+kap**2
        Zin=Zin+h[i]*Z/den; G=G+kap*e[i]/den
    return Zin,G
def pole1(Lm,R0,dR,sig): return lambda s: s*Lm+R0+dR*s/(s+sig)
def run(p,M,mode):
    k=ref.line_consts(**p); c=k['c']; L=p['L']; Rp=k['Rp']; r=p['D']/2; nu=k['nu']; Ar=k['A']
    xm=2*np.pi*300*L/c; tp=mdl.tail_params(M,mdl.default_x_fit(M,xm))
    lam=np.r_[(np.arange(1,M+1)-0.5)*np.pi, tp['lam_r']]; w=c*lam/L
    wts=np.r_[2/lam[:M]**2, tp['eta']/tp['lam_r']**2]
    Zw=ref.Zser(1j*w,**p); phi=0.3
    def fit1(i,R0):
        sig=phi*w[i]; dR=(Zw[i].real-R0)*(1+phi**2); Lm=(Zw[i].imag-phi*(Zw[i].real-R0))/w[i]; return pole1(Lm,R0,dR,sig)
    Z=[fit1(i,Rp) for i in range(M+1)]; ns=3*(M+1)
    if mode in ('tail_nofric','tail+last_frozen','all_frozen_but1'):
        # tail: R' + s*ImZ/w (no state)
        Z[M]=pole1(Zw[M].imag/w[M],Rp,0,1.0); ns-=1
    if mode=='tail+last_frozen':
        R3=Zw[M-1].real; Z[M-1]=pole1(Zw[M-1].imag/w[M-1],R3,0,1.0); ns-=1
        R01=Rp-wts[M-1]*(R3-Rp)/wts[0]; Z[0]=fit1(0,R01)
    if mode=='all_frozen_but1':
        ex=0
        for i in range(1,M):
            Ri=Zw[i].real; Z[i]=pole1(Zw[i].imag/w[i],Ri,0,1.0); ns-=1; ex+=wts[i]*(Ri-Rp)
        Z[0]=fit1(0,Rp-ex/wts[0])
    if mode=='mode1_2poles':
        # mode 1: R' + dRa s/(s+siga) + dRb s/(s+sigb) + s Lm, siga = 26.4 nu/r^2, sigb=phi w1
        siga=26.4*nu/r**2; sigb=phi*w[0]; wa=siga
        Za=ref.Zser(1j*wa,**p)
        ga=lambda om,sg: 1j*om/(1j*om+sg)
        # unknowns Lm,dRa,dRb: Re at w1, Im at w1, Re at wa
        Amat=np.array([[0,ga(w[0],siga).real,ga(w[0],sigb).real],[w[0],ga(w[0],siga).imag,ga(w[0],sigb).imag],[0,ga(wa,siga).real,ga(wa,sigb).real]])
        rhs=np.array([Zw[0].real-Rp,Zw[0].imag,Za.real-Rp])
        Lm,dRa,dRb=np.linalg.solve(Amat,rhs)
        Z[0]=lambda s: s*Lm+Rp+dRa*s/(s+siga)+dRb*s/(s+sigb); ns+=1
    f=grid(p); s=2j*np.pi*f; t=ref.two_port(s,**p)
    Zi,Gb=fd(s,p,M,Z,tp)
    ez,eg=errs(Zi,t['Zin']),errs(Gb,t['Gblk'])
    return ns, ez, eg
    print("%-18s b=%.1f L=%4.1f D=%4.1f M=%d states=%2d | Zin %.2f dB %.1f deg | Gblk %.2f dB %.1f deg"%(mode,p['beta']/1e9,p['L'],p['D']*1e3,M,ns,*ez,*eg))


def main():
    print("Reference-model checks (reference._checks):")
    ref._checks()
    print("zhat closed form vs scipy, max rel err over Omega 1e-3..1e6: %.2e" % mdl._check_zhat())
    P = dict(ref.DEFAULT)
    k = ref.line_consts(**P)
    print("=" * 100)
    print("Default line: rho=%g mu=%g beta=%g L=%g D=%g | c=%.2f m/s, R=%.5e Pa s/m^3, Zc=%.4e, Dn=%.5f"
          % (P['rho'], P['mu'], P['beta'], P['L'], P['D'], k['c'], k['R'], k['Zc0'], k['Dn']))
    print("x_max = w_max L/c = %.4f = %.4f pi;  quarter-wave modes in band: %d"
          % (2 * np.pi * FMAX * P['L'] / k['c'], 2 * FMAX * P['L'] / k['c'],
             mdl.n_modes_in_band(P['rho'], P['beta'], P['L'], FMAX)))
    # --- check: eig-based response == direct solve
    A, B, C, Dm, info = mdl.build_ss(*[P[q] for q in ('rho', 'mu', 'beta', 'L', 'D')], 3)
    fchk = np.array([1.0, 53.0, 107.0, 300.0])
    d1 = np.max(np.abs(ss_resp(A, B, C, Dm, fchk) - mdl.freqresp(A, B, C, Dm, fchk)) /
                np.abs(mdl.freqresp(A, B, C, Dm, fchk)))
    print("check eig-response vs direct solve: max rel diff %.1e" % d1)
    # --- check: closed-form per-mode friction equals exact Z at the mode frequency
    Zex = ref.Zser(1j * info['w'], **P)
    s_ = 1j * info['w']
    Zmod = s_ * info['Lm'] + info['Rp'] + info['dR'] * s_ / (s_ + info['sig'])
    print("check per-mode friction Z_i(j w_i) vs exact Z(j w_i): max rel diff %.1e"
          % np.max(np.abs(Zmod / Zex - 1)))

    print("\nTable 1: default line, proposed model (1 friction pole per mode) and variants")
    print("  variant                 M  states | Zin dB  Zin deg | Gblk dB Gblk deg | DC: pL/P0-1  (pL/QL)/(-R)-1  q0/QL-1")
    f = grid(P)
    s = 2j * np.pi * f
    tp = ref.two_port(s, **P)
    for M in range(1, 8):
        for label, kw in (("1-pole friction (prop.)", dict()), ("prop. + lf pole mode 1", dict(lf_pole=True)),
                          ("steady friction R' only", dict(friction=False))):
            ez, eg, info, st, (A, B, C, Dm, H, _, _) = case_errors(P, M, **kw)
            G0 = mdl.dc_gain(A, B, C, Dm)
            print("  %-23s %d  %4d   | %6.2f  %6.1f  | %6.2f  %6.1f  | %9.1e  %12.1e  %9.1e  %s"
                  % (label, M, info['n_states'], ez[0], ez[1], eg[0], eg[1], G0[0, 0] - 1,
                     G0[0, 1] / (-k['R']) - 1, G0[1, 1] - 1, "" if st else "UNSTABLE"))
        Zi, Gb = modal_fd(s, P, M, lambda s: ref.Zser(s, **P))
        ez, eg = errs(Zi, tp['Zin']), errs(Gb, tp['Gblk'])
        print("  %-23s %d  (%2d)   | %6.2f  %6.1f  | %6.2f  %6.1f  |" % ("ideal (exact Z, +tail)", M, 2 * M + 2, ez[0], ez[1], eg[0], eg[1]))
        Zi, Gb = modal_fd(s, P, M, lambda s: ref.Zser(s, **P), resid=False)
        ez, eg = errs(Zi, tp['Zin']), errs(Gb, tp['Gblk'])
        print("  %-23s %d  (%2d)   | %6.2f  %6.1f  | %6.2f  %6.1f  |" % ("ideal, no tail mode", M, 2 * M, ez[0], ez[1], eg[0], eg[1]))

    print("\nTable 2: sensitivity of the proposed model to the friction-pole ratio phi = sig_i/w_i (default line)")
    print("  phi    M=3 Zin dB/deg   M=4 Zin dB/deg   M=5 Zin dB/deg")
    for phi in (0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5):
        row = []
        for M in (3, 4, 5):
            ez, eg, info, st, _ = case_errors(P, M, phi=phi)
            row.append("%5.2f / %5.1f" % ez)
        print("  %.2f   %s" % (phi, "    ".join(row)))

    print("\nTable 3: eigenvalues of the default model (M=3 and M=4) vs exact poles of the dissipative line")
    ep = exact_poles(P, 6)
    for M in (3, 4):
        A, B, C, Dm, info = mdl.build_ss(*[P[q] for q in ('rho', 'mu', 'beta', 'L', 'D')], M)
        osc, real = mdl.modal_eigs(A)
        print("  M=%d (%d states): oscillatory eigenvalues" % (M, info['n_states']))
        print("    k   f_model[Hz]  zeta_model   |  f_exact[Hz]  zeta_exact   (exact: cosh(Gamma L)=0)")
        for i, ev in enumerate(osc):
            fm, zm = abs(ev) / (2 * np.pi), -ev.real / abs(ev)
            if i < M:
                e = ep[i]
                print("    %d   %9.3f   %9.5f   |  %9.3f   %9.5f" % (i + 1, fm, zm, abs(e) / (2 * np.pi), -e.real / abs(e)))
            else:
                print("    tail %8.3f   %9.5f   |  (pseudo-mode for k>%d; exact k=%d: %.3f Hz)" % (fm, zm, M, M + 1, abs(ep[M]) / (2 * np.pi)))
        print("    real eigenvalues (friction states) [1/s]:", " ".join("%.1f" % v for v in real))

    print("\nTable 4: geometry / bulk-modulus sweep, proposed model. M_band = number of quarter-wave modes")
    print("        <= 300 Hz; M_req = smallest M meeting 1 dB / 10 deg on BOTH Zin and Gblk (searched up to M_band+4)")
    print("  beta[GPa]  L[m]  D[mm]    Dn     M_band | M=M_band: Zin dB/deg  Gblk dB/deg | M=M_band+1: Zin dB/deg  Gblk dB/deg | M_req states | with lf pole: M_req states (Zin dB/deg Gblk dB/deg)")
    worst = []
    for beta in (0.2e9, 1.4e9, 2.0e9):
        for L in (1.0, 6.0, 12.0):
            for D in (5e-3, 7.9e-3, 12e-3):
                p = dict(P, beta=beta, L=L, D=D)
                Mb = max(1, mdl.n_modes_in_band(p['rho'], beta, L, FMAX))
                res = {}
                Mreq = None
                for M in range(Mb, Mb + 5):
                    ez, eg, info, st, _ = case_errors(p, M)
                    res[M] = (ez, eg, st)
                    if Mreq is None and st and ez[0] <= TOL_DB and ez[1] <= TOL_DEG and eg[0] <= TOL_DB and eg[1] <= TOL_DEG:
                        Mreq = M
                        break
                e0 = res[Mb]
                e1 = res.get(Mb + 1)
                kk = ref.line_consts(**p)
                s1 = ("%5.2f/%5.1f   %5.2f/%5.1f" % (e1[0][0], e1[0][1], e1[1][0], e1[1][1])) if e1 else "  (met at M_band)     "
                Mlf = None
                for M in range(Mb, Mb + 5):
                    ez, eg, info, st, _ = case_errors(p, M, lf_pole=True)
                    if st and ez[0] <= TOL_DB and ez[1] <= TOL_DEG and eg[0] <= TOL_DB and eg[1] <= TOL_DEG:
                        Mlf = (M, info['n_states'], ez, eg)
                        break
                print("  %5.1f   %5.1f  %5.1f  %.5f  %3d    |  %5.2f/%5.1f   %5.2f/%5.1f       |  %s          | %s | %s"
                      % (beta / 1e9, L, D * 1e3, kk['Dn'], Mb, e0[0][0], e0[0][1], e0[1][0], e0[1][1], s1,
                         ("%2d  %3d" % (Mreq, 3 * (Mreq + 1))) if Mreq else "none   ",
                         ("%2d  %3d  (%.2f/%.1f %.2f/%.1f)" % (Mlf[0], Mlf[1], Mlf[2][0], Mlf[2][1], Mlf[3][0], Mlf[3][1])) if Mlf else "none"))
                worst.append((p, Mb, Mreq))

    print("\nTable 4b: rule M = #quarter-wave modes below 1.3 f_max (model.recommended_n_modes), lf_pole=True")
    w4 = [0, 0, 0, 0]
    allst = True
    for beta in (0.2e9, 1.4e9, 2.0e9):
        for L in (1.0, 6.0, 12.0):
            for D in (5e-3, 7.9e-3, 12e-3):
                p = dict(P, beta=beta, L=L, D=D)
                M = mdl.recommended_n_modes(p['rho'], beta, L, FMAX)
                ez, eg, info, st, _ = case_errors(p, M, lf_pole=True)
                allst &= st
                w4 = [max(w4[0], ez[0]), max(w4[1], ez[1]), max(w4[2], eg[0]), max(w4[3], eg[1])]
                print("  beta=%.1f L=%4.1f D=%4.1f: M=%2d states=%2d  Zin %.2f dB %.1f deg  Gblk %.2f dB %.1f deg"
                      % (beta / 1e9, L, D * 1e3, M, info['n_states'], ez[0], ez[1], eg[0], eg[1]))
    print("  worst over the 27 cases: Zin %.2f dB %.1f deg, Gblk %.2f dB %.1f deg; all stable: %s" % (*w4, allst))

    print("\nTable 5: DC exactness over the sweep (proposed model, M = M_req or M_band+4)")
    mx = [0, 0, 0]
    for p, Mb, Mreq in worst:
        A, B, C, Dm, info = mdl.build_ss(p['rho'], p['mu'], p['beta'], p['L'], p['D'], Mreq or Mb + 4)
        G0 = mdl.dc_gain(A, B, C, Dm)
        R = ref.line_consts(**p)['R']
        mx = [max(mx[0], abs(G0[0, 0] - 1)), max(mx[1], abs(G0[0, 1] / (-R) - 1)), max(mx[2], abs(G0[1, 1] - 1))]
    print("  max |pL/P0 - 1| = %.1e,  max |(pL/QL)/(-R) - 1| = %.1e,  max |q0/QL - 1| = %.1e" % tuple(mx))

    print("\nTable 6: lumped segments (n_seg series Z dx + shunt compliance; with the EXACT Z(s) per segment,")
    print("        i.e. a lower bound on segments; states = 2 n_seg + friction states), default line")
    print("  n_seg  states(min)  Zin dB  Zin deg | Gblk dB Gblk deg")
    for n in (2, 4, 8, 12, 16, 24, 32, 48, 64, 96):
        Zi, Gb = mdl.lumped_Zin_Gblk(s, P['rho'], P['mu'], P['beta'], P['L'], P['D'], n, lambda s: ref.Zser(s, **P))
        ez, eg = errs(Zi, tp['Zin']), errs(Gb, tp['Gblk'])
        print("  %4d   %5d        %6.2f  %6.1f  | %6.2f  %6.1f" % (n, 2 * n, ez[0], ez[1], eg[0], eg[1]))

    print("\nTable 8: fewer states than the proposed model (frequency-domain evaluation of the same modal form)")
    print("  base = proposed; tail_nofric = tail mode without friction state (R' + s ImZ/w);")
    print("  tail+last_frozen = also mode M frozen R+sL at w_M, DC restored via mode-1 R0; all_frozen_but1 = only mode 1 has a pole")
    for mode in ('base', 'tail_nofric', 'tail+last_frozen', 'all_frozen_but1', 'mode1_2poles'):
        for p, M in ((P, 3), (P, 4), (dict(P, D=12e-3), 3), (dict(P, L=1.0, D=12e-3), 2)):
            ns, ez, eg = run(p, M, mode)
            print("  %-18s beta=%.1f L=%4.1f D=%4.1f M=%d states=%2d | Zin %.2f dB %.1f deg | Gblk %.2f dB %.1f deg"
                  % (mode, p['beta'] / 1e9, p['L'], p['D'] * 1e3, M, ns, *ez, *eg))

    print("\nTable 9: tail pseudo-mode constants (dimensionless, depend only on M and x_fit) for the default band")
    xm = 2 * np.pi * FMAX * P['L'] / k['c']
    for M in range(1, 8):
        xf = mdl.default_x_fit(M, xm)
        tpp = mdl.tail_params(M, xf)
        print("  M=%d x_fit/pi=%.4f: lam_r/pi=%.4f eta=%.4f eps=%.4f d=%.4f (d_M=%.4f, T2=%.5f)"
              % (M, xf / np.pi, tpp['lam_r'] / np.pi, tpp['eta'], tpp['eps'], tpp['d'], tpp['d_M'], tpp['T2']))

    print("\nTable 10: default-line per-mode coefficients, M=3 (proposed, lf_pole=False)")
    A, B, C, Dm, info = mdl.build_ss(*[P[q] for q in ('rho', 'mu', 'beta', 'L', 'D')], 3)
    for i in range(4):
        print("  mode %s: f_i=%.3f Hz  Omega_i=%.1f  sig_i=%.2f 1/s  dR_i/R'=%.4f  Lm_i/(rho/A)=%.5f  h_i*L=%.4f  e_i*L=%.4f  g_i=%.4f"
              % (str(i + 1) if i < 3 else 'tail', info['w'][i] / 2 / np.pi, info['w'][i] * (P['D'] / 2)**2 / k['nu'],
                 info['sig'][i], info['dR'][i] / info['Rp'], info['Lm'][i] / (P['rho'] / k['A']), info['h'][i] * P['L'],
                 info['e'][i] * P['L'], info['g'][i]))
    print("  d = %.5f" % info['d'])

    print("\nTable 7: q_0 (pump-end flow, states only) error of the proposed model, default line (info only)")
    for M in (3, 4):
        ez, eg, info, st, (A, B, C, Dm, H, f, tp2) = case_errors(P, M)
        e_qP = errs(H[:, 1, 0], tp2['H'][1, 0])
        e_qQ = np.abs(H[:, 1, 1] - tp2['H'][1, 1])
        m20 = f <= 20
        rq = H[:, 1, 0] / tp2['H'][1, 0]
        im = np.argmax(np.abs(np.log(np.abs(rq))))
        print("  M=%d: q0/P0 max err %.2f dB %.1f deg (worst at %.1f Hz; f<=20 Hz: %.2f dB %.1f deg); |q0/QL error| max %.3f (f<=20 Hz: %.3f) (exact q0/QL = 1/cosh)"
              % (M, e_qP[0], e_qP[1], f[im], *errs(H[m20, 1, 0], tp2['H'][1, 0][m20]), e_qQ.max(), e_qQ[m20].max()))


if __name__ == "__main__":
    main()
