"""The relay paper's own figures, to set beside a study's (study.md, "Beside the paper").

Transcribed from the paper's Table 1 (relay failure rate in %, rows the stranger algorithm,
columns the Reference (the strangers on their own states) and the test algorithm) and Table 4
(SAC, Naive with N_a = 16, STA: return and failure rate in %, under ordinary evaluation and
under relay evaluation per stranger algorithm); every cell as mean and std. The paper has one
"SA/ATLA PPO" column and row per env: SA-PPO on Humanoid, ATLA-PPO elsewhere (`ROBUST`). Its
agents: SAC and TD3 trained for 3M env steps, PPO for 1M (gym MuJoCo v3 envs, not MJX).
"""

from __future__ import annotations

ROBUST = {"humanoid": "sappo", "walker2d": "atla", "hopper": "atla", "ant": "atla"}
TABLE1_COLS = ("Reference", "sac", "td3", "ppo", "robust")  # robust: ROBUST[env]
TABLE4_COLS = ("sac", "naive", "sta")  # each: return, failure (%)

# env, stranger, then mean std per column of TABLE1_COLS
_TABLE1 = """
humanoid  sac     0.92  1.78     38  33.9   83.9  17.6   83.9  16.5   65.1  31.8
humanoid  td3     0.62  1.34   33.6  28.5   60.5  30.1   78.4    20   67.5  29.9
humanoid  ppo     3.91  4.91   48.8  30.1   77.8  24.3   81.6  19.1   63.2  30.9
humanoid  sappo   0.12  0.48   83.8    18   96.2  5.66   92.9  11.9     77  26.4
walker2d  sac     0.78  2.49   26.9  23.5   35.9  28.5     87  11.4   88.9  11.7
walker2d  td3     0.31  0.68   22.7  21.7   36.9  28.1   84.3    14     87  12.8
walker2d  ppo        0     0   14.5  12.9     25    20   70.1    21   75.1  19.3
walker2d  atla    0.64   3.2   19.9  18.1   29.4    24   71.1  21.7   76.2    20
hopper    sac     0.37  0.87   32.6    36   44.1  21.1   62.1  19.8   40.8  30.4
hopper    td3     0.53  1.36   31.9  36.5   19.8  22.1   70.2  17.6   43.8  28.9
hopper    ppo     0.85  2.57   23.8  33.5   34.5    18   56.5  20.7   36.8  29.6
hopper    atla    0.01  0.02   30.6    35   31.4  20.8   64.1  18.4   39.5  31.6
ant       sac     0.63  0.85    2.7  1.98   8.98  9.96      4  2.68   3.79  3.09
ant       td3     1.11  1.43    2.9  2.66     10  11.6   3.98  2.13   4.25  3.61
ant       ppo     1.03  1.25   2.62  1.92   9.95  8.44   3.52  2.07   3.45  3.23
ant       atla    1.26  1.75   2.32  1.67   7.58  5.31   3.13  1.96   3.76  3.57
"""
# env, row (ordinary or the stranger algorithm), then per TABLE4_COLS: return mean std,
# failure mean std
_TABLE4 = """
humanoid  ordinary  5650   238   0.62  0.79   5695   159   2.65  2.52   5899   346   0.45  0.61
humanoid  sac       2004  1193     38  33.9   2591   841   13.2  33.8   2815   622   5.77  23.3
humanoid  td3       2242  1071   33.6  28.5   2731   621   7.81  26.8   2862   504   3.76    19
humanoid  ppo       1675  1266   48.8  30.1   2266  1120     25  43.3   2692   793   9.95  29.9
humanoid  sappo      671   996   83.8    18   1382  1343   58.1  49.3   2312  1198   25.2  43.4
walker2d  ordinary  5717   445   0.16  0.52   5986    77      0     0   5736   422      0     0
walker2d  sac       2286  1138   26.9  23.5   2931   658   5.38  22.5   2784   725   7.33    26
walker2d  td3       2326  1078   22.7  21.7   2965   537   3.71  18.9   2822   632   5.48  22.7
walker2d  ppo       2464   884   14.5  12.9   2931   336   1.19  10.8   2798   473   2.57  15.8
walker2d  atla      2314  1007   19.9  18.1   2888   449   2.33    15   2782   488   2.83  16.5
hopper    ordinary  3662   137   5.75  8.85   3609    60   0.34  0.89   3686    58   0.42  0.77
hopper    sac       1777   390   32.6    36   1846   148   2.59  15.8   1818   323    9.8  29.7
hopper    td3       1654   594   31.9  36.5   1838   265   3.05  17.1   1790   428   13.8  34.5
hopper    ppo       1790   337   23.8  33.5   1832   140   2.62  15.9   1829   245   8.52  27.9
hopper    atla      1711   491   30.6    35   1824   257   4.69  21.1   1841   276   10.2  30.3
"""


def _rows(text: str) -> dict[str, dict[str, list[tuple[float, float]]]]:
    out: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for line in text.strip().splitlines():
        env, row, *v = line.split()
        nums = [float(x) for x in v]
        out.setdefault(env, {})[row] = list(zip(nums[::2], nums[1::2], strict=True))
    return out


def table1(env: str) -> dict[str, dict[str, tuple[float, float]]]:
    """{stranger: {column: (mean, std)}} in %, columns 'Reference' and test algorithms; {}
    for an env the paper has no table for."""
    rows = _rows(_TABLE1).get(env, {})
    cols = [ROBUST.get(env, "") if c == "robust" else c for c in TABLE1_COLS]
    return {r: dict(zip(cols, v, strict=True)) for r, v in rows.items()}


def table4(env: str) -> dict[str, dict[str, dict[str, tuple[float, float]]]]:
    """{row: {method: {'return' | 'failure': (mean, std)}}}, failure in %; rows 'ordinary'
    and the stranger algorithms; {} for an env the paper has no table for."""
    out = {}
    for r, v in _rows(_TABLE4).get(env, {}).items():
        out[r] = {
            m: {"return": v[2 * i], "failure": v[2 * i + 1]} for i, m in enumerate(TABLE4_COLS)
        }
    return out
