// A minimal reader for the 16-bit greyscale, non-interlaced PNGs of the test data (the
// depth frames), so the C# test needs nothing beyond Mono's class library.
using System;
using System.IO;
using System.IO.Compression;

static class Png16
{
    static uint BigEndian(byte[] b, int i) { return (uint)(b[i] << 24 | b[i + 1] << 16 | b[i + 2] << 8 | b[i + 3]); }

    /// <summary>Decode into dst, row y starting at y * strideSamples (padding untouched).</summary>
    public static void ReadInto(string path, int width, int height, ushort[] dst, int strideSamples)
    {
        var png = File.ReadAllBytes(path);
        var sig = new byte[] { 137, 80, 78, 71, 13, 10, 26, 10 };
        for (int i = 0; i < 8; i++) if (png[i] != sig[i]) throw new InvalidDataException(path + ": not a PNG");
        var idat = new MemoryStream();
        for (int pos = 8; pos + 8 <= png.Length;)
        {
            int len = (int)BigEndian(png, pos);
            string type = System.Text.Encoding.ASCII.GetString(png, pos + 4, 4);
            int body = pos + 8;
            if (type == "IHDR")
            {
                if (BigEndian(png, body) != width || BigEndian(png, body + 4) != height)
                    throw new InvalidDataException(path + ": expected " + width + "x" + height);
                if (png[body + 8] != 16 || png[body + 9] != 0 || png[body + 12] != 0)
                    throw new InvalidDataException(path + ": expected 16-bit greyscale, not interlaced");
            }
            else if (type == "IDAT") idat.Write(png, body, len);
            else if (type == "IEND") break;
            pos = body + len + 4; // + CRC
        }
        idat.Position = 2; // zlib header; DeflateStream reads the raw deflate data
        int rowBytes = 2 * width;
        var raw = new byte[(rowBytes + 1) * height];
        using (var z = new DeflateStream(idat, CompressionMode.Decompress))
        {
            int got = 0, n;
            while (got < raw.Length && (n = z.Read(raw, got, raw.Length - got)) > 0) got += n;
            if (got != raw.Length) throw new InvalidDataException(path + ": truncated image data");
        }
        var prev = new byte[rowBytes];
        var cur = new byte[rowBytes];
        const int bpp = 2;
        for (int y = 0; y < height; y++)
        {
            int o = y * (rowBytes + 1);
            byte filter = raw[o];
            for (int x = 0; x < rowBytes; x++)
            {
                int a = x >= bpp ? cur[x - bpp] : 0, b = prev[x], c = x >= bpp ? prev[x - bpp] : 0;
                int v = raw[o + 1 + x];
                switch (filter)
                {
                    case 0: break;
                    case 1: v += a; break;
                    case 2: v += b; break;
                    case 3: v += (a + b) >> 1; break;
                    case 4:
                        int p = a + b - c, pa = Math.Abs(p - a), pb = Math.Abs(p - b), pc = Math.Abs(p - c);
                        v += pa <= pb && pa <= pc ? a : pb <= pc ? b : c;
                        break;
                    default: throw new InvalidDataException(path + ": bad filter " + filter);
                }
                cur[x] = (byte)v;
            }
            for (int x = 0; x < width; x++) dst[y * strideSamples + x] = (ushort)(cur[2 * x] << 8 | cur[2 * x + 1]);
            var t = prev; prev = cur; cur = t;
        }
    }
}
