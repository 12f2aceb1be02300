/* Reports the size and field offsets of every record in records.h, so that the host can check them
   against its numpy mirrors (host/records.py) before it trusts a buffer layout. */
#include "records.h"

#define OFF(type, field) ((uint)(size_t)&(((type*)0)->field))

__kernel void layout_check(__global uint* out)
{
    uint k = 0;
    out[k++] = sizeof(work_item);   out[k++] = OFF(work_item, u0);  out[k++] = OFF(work_item, levels);
    out[k++] = sizeof(clip_patch);  out[k++] = OFF(clip_patch, y);  out[k++] = OFF(clip_patch, w);
    out[k++] = sizeof(world_patch); out[k++] = OFF(world_patch, y); out[k++] = OFF(world_patch, z);
    out[k++] = sizeof(leaf_slot);   out[k++] = OFF(leaf_slot, depth_bits); out[k++] = OFF(leaf_slot, t);
    out[k++] = OFF(leaf_slot, normal);
    out[k++] = sizeof(leaf_record); out[k++] = OFF(leaf_record, i0); out[k++] = OFF(leaf_record, k2);
    out[k++] = sizeof(hit_record);  out[k++] = OFF(hit_record, u);  out[k++] = OFF(hit_record, levels);
    out[k++] = OFF(hit_record, normal);
    out[k++] = sizeof(material);    out[k++] = OFF(material, ka);   out[k++] = OFF(material, specular_color);
    out[k++] = OFF(material, exponent);
}
